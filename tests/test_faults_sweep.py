"""Fault injection, sweeps: a resume with a changed spec, a scheduler that never answers, an
output that is a file, a sweep too large to expand.

Serial runs (no Dask) on the own flat test system of ``tests/test_sweep_system.py``, short.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest

from flatmpc.cli import main
from flatmpc.errors import FileError
from flatmpc.sweep import SpecError, load_spec, run_sweep
from flatmpc.sweep import runner as sweep_runner

OWN_MODEL = Path(__file__).with_name("test_sweep_system.py")

SPEC = f"""
model = "{OWN_MODEL.as_posix()}"
controllers = ["dfff"]
seed = 1
duration = 0.2

[reference]
y = 0.3
"""


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, list[str]]:
    code = main(list(argv))
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return code, err


def test_resume_with_another_reference_is_refused_unless_restarted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    first = run_sweep(load_spec(SPEC), out, serial=True, progress=False)
    assert len(first) == 1 and first.loc[0, "outcome"] == "completed"
    other = SPEC.replace("y = 0.3", "y = 0.5")
    assert load_spec(other).key != load_spec(SPEC).key
    spec_file = tmp_path / "other.toml"
    spec_file.write_text(other)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, err = _cli(capsys, "sweep", str(spec_file), "--out", str(out), "--serial", "--no-progress")
    assert code == 2 and len(err) == 1, err
    assert "the spec changed: reference" in err[0] and "0.3" in err[0] and "0.5" in err[0] and "--restart" in err[0]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing written, spec.toml kept
    with pytest.raises(SpecError, match="reference"):
        run_sweep(load_spec(other), out, serial=True, progress=False)
    # the row id holds the reference: the new spec's row is not the old one
    code, err = _cli(capsys, "sweep", str(spec_file), "--out", str(out), "--serial", "--no-progress", "--restart")
    assert code == 0, err
    table = pd.read_parquet(out / "results.parquet")
    assert len(table) == 1 and table.loc[0, "row_id"] != first.loc[0, "row_id"]
    assert (out / "spec.toml").read_text() == other
    assert table.loc[0, "y_error_rms"] != pytest.approx(first.loc[0, "y_error_rms"])


def test_growing_the_spec_is_still_a_resume(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    run_sweep(load_spec(SPEC), out, serial=True, progress=False)
    grown = run_sweep(load_spec(SPEC.replace('["dfff"]', '["dfff", "lqr"]')), out, serial=True, progress=False)
    assert grown.attrs["timing"]["n_run"] == 1 and len(grown) == 2
    monkeypatch.setattr(sweep_runner, "run_row", lambda *a: pytest.fail("ran a row again"))
    again = run_sweep(load_spec(SPEC.replace('["dfff"]', '["dfff", "lqr"]')), out, serial=True, progress=False)
    assert again.attrs["timing"]["n_run"] == 0


def test_out_naming_a_file_is_refused_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text(SPEC)
    (tmp_path / "taken").write_text("the user's file")
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(sweep_runner, "_connect", lambda *a: pytest.fail("started a cluster"))
    code, err = _cli(capsys, "sweep", str(spec_file), "--out", str(tmp_path / "taken"), "--no-progress")
    assert code == 1 and len(err) == 1 and "is not a folder" in err[0], err  # as every command (flatmpc.cli)
    assert (tmp_path / "taken").read_text() == "the user's file" and list((tmp_path / "tmp").iterdir()) == []
    with pytest.raises(FileError, match="is not a folder"):
        run_sweep(load_spec(SPEC), tmp_path / "taken", serial=True, progress=False)


_BIG_GRID = ('\n[grid]\n"dfff.bandwidth" = [' + ", ".join(["1.0"] * 2000) + ']\n"road.height" = ['
             + ", ".join(["0.1"] * 1000) + "]")


@pytest.mark.parametrize(("change", "runs"), [(("y = 0.3", "y = 0.3\n[sampling]\nn = 200000000"), "2e+08"),
                                             (("y = 0.3", "y = 0.3" + _BIG_GRID), "2e+06")])
def test_a_sweep_too_large_is_refused_up_front(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               change: tuple[str, str], runs: str) -> None:
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text(SPEC.replace(*change))
    t0 = time.perf_counter()
    code, err = _cli(capsys, "sweep", str(spec_file), "--out", str(tmp_path / "out"), "--serial", "--no-progress")
    assert time.perf_counter() - t0 < 5
    assert code == 2 and len(err) == 1 and f"expands to {runs} runs" in err[0] and "at most 1,000,000" in err[0], err
    assert not (tmp_path / "out").exists()


def test_plan_with_too_many_points_is_refused_up_front(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    t0 = time.perf_counter()
    code, err = _cli(capsys, "plan", "two_tank", "--from", "h2=10", "--to", "h2=15", "--T", "120",
                     "--points", str(10**11), "--out", str(tmp_path / "out"))
    assert time.perf_counter() - t0 < 10
    assert code == 2 and len(err) == 1 and "--points 100000000000 would need about" in err[0], err
    assert "nothing was allocated" in err[0] and "duration" not in err[0]
    assert not (tmp_path / "out").exists()


@pytest.fixture()
def silent_port() -> Iterator[int]:
    """A TCP port on 127.0.0.1 that accepts connections and never answers."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(16)
    accepted: list[socket.socket] = []

    def accept() -> None:
        while True:
            try:
                accepted.append(server.accept()[0])
            except OSError:
                return

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    yield server.getsockname()[1]
    try:
        server.shutdown(socket.SHUT_RDWR)  # wakes the accept() above
    except OSError:
        pass
    server.close()
    for conn in accepted:
        conn.close()
    thread.join(5)


@pytest.mark.slow
def test_scheduler_that_never_answers_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, silent_port: int
) -> None:
    monkeypatch.setattr(sweep_runner, "CONNECT_TIMEOUT", "2s")
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text(SPEC)
    out = tmp_path / "out"
    t0 = time.perf_counter()
    code, err = _cli(capsys, "sweep", str(spec_file), "--out", str(out), "--scheduler",
                     f"tcp://127.0.0.1:{silent_port}", "--no-progress")
    assert time.perf_counter() - t0 < 30  # the 2 s stated, validation and imports
    assert code == 2 and len(err) == 1, err
    assert "cannot reach the Dask scheduler" in err[0] and "no answer within 2 s" in err[0]
    assert not out.exists()


def test_a_dispersion_of_a_parameter_whose_nominal_is_zero_is_refused(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """A [plant] dispersion is a factor of the nominal value: on a nominal 0 every run would get 0 (it had run
    with exit 0 and p = 0 in every row); one line says so and how to give absolute values."""
    model = tmp_path / "zero_drift.py"
    model.write_text(OWN_MODEL.read_text().replace('Parameter(e, 0.4, "1/(m s)"', 'Parameter(e, 0.0, "1/(m s)"'))
    spec_file = tmp_path / "spec.toml"
    dispersed = '\n[plant]\ne = ["uniform", 0.5, 1.5]\n'
    spec_file.write_text(SPEC.replace(OWN_MODEL.as_posix(), model.as_posix()) + dispersed)
    code, err = _cli(capsys, "sweep", str(spec_file), "--out", str(tmp_path / "out"), "--serial", "--no-progress")
    assert code == 2 and len(err) == 1 and "nominal value is 0" in err[0] and '"plant.e" = [' in err[0], err
    assert not (tmp_path / "out").exists()


def test_road_options_set_the_scenarios_named_road_and_refuse_an_object(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    """A "road.<option>" axis without a road name sets the scenario's own named road (our system's "bump"); a
    scenario whose road is an object has no options to set: one line, exit 2, before any run (the options had been
    handed to a "zero" road the spec never named)."""
    from flatmpc.sweep import runner

    named = tmp_path / "named.toml"
    named.write_text(SPEC + '\n[grid]\n"road.height" = [0.01, 0.02]\n')
    assert len(runner.validate(load_spec(named))) == 2
    model = tmp_path / "object_road.py"
    model.write_text(OWN_MODEL.read_text().replace('road="bump"', 'road=__import__("flatmpc.roads", fromlist=["Bump"])'
                                                   '.Bump(height=0.01, length=0.1, speed=1.0, start=0.1)'))
    spec_file = tmp_path / "object.toml"
    spec_file.write_text(SPEC.replace(OWN_MODEL.as_posix(), model.as_posix()) + '\n[grid]\n"road.height" = [0.01]\n')
    code, err = _cli(capsys, "sweep", str(spec_file), "--out", str(tmp_path / "out"), "--serial", "--no-progress")
    assert code == 2 and len(err) == 1 and "road options apply to a named road" in err[0] and "Bump object" in err[0]
