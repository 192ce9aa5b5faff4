"""flatmpc sweep: spec validation, expansion, a real LocalCluster against a serial run, resume, a killed worker.

The runs use the own flat test system of ``tests/test_sweep_system.py`` (nonlinear state map,
operating point away from 0, v bounds that bind), fixed seeds.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from flatmpc.cli import main
from flatmpc.sweep import SpecError, expand, load_spec, run_sweep
from flatmpc.sweep import runner as sweep_runner
from flatmpc.sweep.plots import pareto_front, write_plots

OWN_MODEL = Path(__file__).with_name("test_sweep_system.py")
TIMING = ("task_seconds", "task_cpu_seconds", "run_seconds", "step_time_median", "step_time_p99")

SPEC = f"""
model = "{OWN_MODEL.as_posix()}"
controllers = ["mpc-df", "dfff"]
seed = 3
road = "bump"

[sampling]
method = "grid"
n = 2

[grid]
"mpc-df.Np" = [5, 8]
"road.height" = [0.05, 0.1]

[plant]
m = ["uniform", 0.8, 1.2]
k = ["normal", 1.0, 0.05]

[noise]
delay = 1
[noise.std]
x1 = 1e-3
d = 1e-3
"""


def _spec(tmp_path: Path, text: str = SPEC, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _close(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    """Equal to 1e-12 (relative, or absolute near 0), NaN where NaN."""
    return bool(np.allclose(a.to_numpy(float), b.to_numpy(float), rtol=1e-12, atol=1e-12, equal_nan=True))


def _numeric(df: pd.DataFrame) -> list[str]:
    return [c for c in df.columns if df[c].dtype.kind in "fi" and c not in TIMING]


# ------------------------------------------------------------------ spec and expansion
@pytest.mark.parametrize(
    ("change", "message"),
    [
        (("[sampling]", "[sampling]\nsmaple = 3"), "unknown key 'smaple'"),
        (('seed = 3', 'seed = 3\nspeed = 2'), "unknown key 'speed'"),
        (("x1 = 1e-3", "x1 = -1e-3"), "must be >= 0"),
        (('"road.height" = [0.05, 0.1]', '"road.height" = []'), "empty list"),
        (('method = "grid"', 'method = "sobol"'), "sampling.method"),
        (('"mpc-df.Np"', '"nmpc.Np"'), "unknown axis prefix 'nmpc'"),
    ],
)
def test_bad_spec_is_one_clear_error(tmp_path: Path, change: tuple[str, str], message: str) -> None:
    text = SPEC.replace(*change)
    assert text != SPEC
    with pytest.raises(SpecError, match=message):
        load_spec(text)


def test_grid_expansion_and_stable_ids() -> None:
    spec = load_spec(SPEC)
    rows = expand(spec)
    assert len(rows) == 2 * 2 * 2 + 2 * 2  # mpc-df: Np x height x samples; dfff: height x samples
    assert len({r.row_id for r in rows}) == len(rows)
    assert all("mpc-df.Np" not in r.value_map for r in rows if r.controller == "dfff")
    seeds = {r.sample: r.seed for r in rows}
    assert all(r.seed == seeds[r.sample] for r in rows)  # common random numbers across controllers
    more = expand(load_spec(SPEC.replace("n = 2", "n = 3")))
    assert {r.row_id for r in rows} < {r.row_id for r in more}  # growing n keeps the old rows' ids


def test_latin_hypercube_is_stratified() -> None:
    text = SPEC.replace('method = "grid"', 'method = "lhs"').replace("n = 2", "n = 10") + (
        '\n[ranges]\n"log:dfff.bandwidth" = [2.0, 20.0]\n"scenario.Np" = [5, 9]\n'
    )
    rows = [r for r in expand(load_spec(text)) if r.controller == "dfff" and r.value_map["road.height"] == 0.05]
    assert len(rows) == 10
    u_bw = [np.log(r.value_map["dfff.bandwidth"] / 2.0) / np.log(10.0) for r in rows]
    u_m = [dict(r.quantiles)["m"] for r in rows]
    assert all(isinstance(r.value_map["scenario.Np"], int) and 5 <= r.value_map["scenario.Np"] <= 9 for r in rows)
    for u in (u_bw, u_m):
        assert sorted(int(x * 10) for x in u) == list(range(10))


# ------------------------------------------------------------------ CLI: bad input, exit 2, nothing written
@pytest.mark.parametrize(
    ("change", "message"),
    [
        (('seed = 3', 'seed = 3\nspeed = 2'), "unknown key 'speed'"),
        (("[plant]", "[plant]\nmass = 2.0"), "unknown parameter of 'sweep_test_system' 'mass'"),
        (('"mpc-df.Np" = [5, 8]', '"mpc-df.Npp" = [5, 8]'), "Npp"),
        (("x1 = 1e-3", "x1 = -1e-3"), "must be >= 0"),
        (('"road.height" = [0.05, 0.1]', '"road.height" = []'), "empty list"),
        (("d = 1e-3", "zz = 1e-3"), "unknown measured signal"),
        (('seed = 3', 'seed = 3\nscenario = "no_such_scenario"'), "no_such_scenario"),
    ],
)
def test_cli_bad_input_exit_2_nothing_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], change: tuple[str, str], message: str
) -> None:
    spec = _spec(tmp_path, SPEC.replace(*change))
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--serial", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flatmpc sweep: error:") and message in err[0], err
    assert not out.exists()


@pytest.mark.slow
def test_cli_unreachable_scheduler(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sweep_runner, "CONNECT_TIMEOUT", "2s")
    out = tmp_path / "out"
    rc = main(["sweep", str(_spec(tmp_path)), "--out", str(out), "--scheduler", "tcp://127.0.0.1:9", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "cannot reach the Dask scheduler" in err[0], err
    assert not out.exists()


# ------------------------------------------------------------------ serial: resume, plots
def test_serial_sweep_resumes_only_missing_rows(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spec = load_spec(SPEC)
    out = tmp_path / "out"
    first = run_sweep(spec, out, serial=True, progress=False)
    assert len(first) == 12 and set(first["outcome"]) == {"completed"}
    assert (out / "results.csv").is_file() and (out / "spec.toml").read_text() == SPEC
    assert first["p_m"].nunique() == 2 and first["seed"].nunique() == 2
    calls: list[str] = []
    real = sweep_runner.run_row

    def counting(spec_, row):  # type: ignore[no-untyped-def]
        calls.append(row.row_id)
        return real(spec_, row)

    monkeypatch.setattr(sweep_runner, "run_row", counting)
    again = run_sweep(spec, out, serial=True, progress=False)
    assert calls == [] and again.equals(first)
    # drop two rows: only they run again, and the table is the same
    pd.DataFrame(first.drop(index=[3, 7])).to_parquet(out / "results.parquet", index=False)
    resumed = run_sweep(spec, out, serial=True, progress=False)
    assert sorted(calls) == sorted(first.loc[[3, 7], "row_id"])
    cols = _numeric(first)
    assert list(resumed["row_id"]) == list(first["row_id"])
    # a reused MPC-DF differs by rounding (~1e-15 relative) after other runs: equal to 1e-12
    assert _close(resumed[cols], first[cols])
    csv = pd.read_csv(out / "results.csv")
    assert np.array_equal(csv[cols].to_numpy(float), resumed[cols].to_numpy(float), equal_nan=True)
    paths = write_plots(resumed, tmp_path, metrics=("position_rms", "force_rms", "velocity_rms"))
    assert all(p.stat().st_size > 1000 for p in paths)


def test_cli_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = SPEC.replace('"mpc-df.Np" = [5, 8]\n', "").replace("n = 2", "n = 1")
    out = tmp_path / "out"
    rc = main(["sweep", str(_spec(tmp_path, text)), "--out", str(out), "--serial", "--plot", "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    assert "4 runs" in capsys.readouterr().out
    assert (out / "pareto.png").is_file() and (out / "distributions.png").is_file()


def test_pareto_front() -> None:
    df = pd.DataFrame({
        "controller": ["a"] * 4 + ["b"], "outcome": ["completed"] * 4 + ["completed"],
        "f1": [1.0, 2.0, 3.0, 2.5, 9.0], "f2": [3.0, 2.0, 1.0, 2.5, 9.0],
    })
    front = pareto_front(df, ("f1", "f2"))
    assert sorted(front.index) == [0, 1, 2, 4]  # (2.5, 2.5) is dominated by (2, 2); b is alone


# ------------------------------------------------------------------ a real LocalCluster
@pytest.fixture(scope="module")
def cluster_client():  # type: ignore[no-untyped-def]
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0")
    client = Client(cluster)
    yield client
    client.close()
    cluster.close()


@pytest.mark.slow
def test_two_workers_equal_serial_and_build_once_per_worker(tmp_path: Path, cluster_client) -> None:  # type: ignore[no-untyped-def]
    spec = load_spec(SPEC)
    serial = run_sweep(spec, tmp_path / "serial", serial=True, progress=False)
    dist = run_sweep(spec, tmp_path / "dask", client=cluster_client, progress=False)
    assert list(dist["row_id"]) == list(serial["row_id"]) and list(dist["seed"]) == list(serial["seed"])
    cols = _numeric(serial)
    assert len(cols) > 10
    assert _close(dist[cols], serial[cols])
    assert dist["worker"].nunique() == 2  # both workers ran rows
    # the import runs on each worker (a captured module global would be pickled by value from here)
    stats = cluster_client.run(lambda: dict(__import__("flatmpc.sweep.task", fromlist=["_"]).CACHE_STATS))
    assert stats and all(s["controllers_built"] >= 1 for s in stats.values()), stats
    configs = 3  # mpc-df with Np 5 and 8, dfff (one controller serves both roads)
    assert all(s["controllers_built"] <= configs for s in stats.values()), stats
    assert sum(s["controllers_built"] for s in stats.values()) < len(dist)


@pytest.mark.slow
def test_killed_worker_still_yields_every_row_once(tmp_path: Path, cluster_client, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    text = SPEC.replace("n = 2", "n = 6").replace('seed = 3', 'seed = 3\nduration = 2.0')
    spec = load_spec(text)
    pids = cluster_client.run(os.getpid)
    victim = sorted(pids.values())[0]
    seen: list[str] = []
    real_add = sweep_runner._Sink.add

    def add(self, rec):  # type: ignore[no-untyped-def]
        seen.append(rec["worker"])
        if len(seen) == 6:
            os.kill(victim, signal.SIGKILL)  # mid-sweep: the nanny restarts it, the scheduler reruns its tasks
        real_add(self, rec)

    monkeypatch.setattr(sweep_runner._Sink, "add", add)
    table = run_sweep(spec, tmp_path / "out", client=cluster_client, progress=False)
    rows = expand(spec)
    assert len(seen) == len(rows) == len(table) == 36
    assert table["row_id"].is_unique and set(table["row_id"]) == {r.row_id for r in rows}
    assert set(table["outcome"]) == {"completed"}
    assert any(w.endswith(f":{victim}") for w in seen[:6])  # the victim had run rows before it was killed
    serial = run_sweep(spec, tmp_path / "serial", serial=True, progress=False)
    cols = _numeric(serial)
    assert _close(table[cols], serial[cols])
