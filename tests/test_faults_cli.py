"""Fault injection, command line and API inputs: every bad input is one line and exit 1/2 (no
traceback without --debug), output targets are checked before any work, Ctrl-C and a closed
pipe end the command cleanly, and the API raises FlatMPCError for bad values.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from faults_model import MODEL_SRC, MODEL_SRC_NO_D, write_model

from flatmpc.cli import main
from flatmpc.controllers.registry import make_controller
from flatmpc.errors import ConfigurationError, MissingFileError
from flatmpc.flatness import derive_flatness
from flatmpc.model_loader import load_model
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.simulation import SimulationResult


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line(err: str, *needles: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.fixture()
def model(tmp_path: Path) -> Path:
    return write_model(tmp_path, MODEL_SRC_NO_D)


# ------------------------------------------------------------------------------------------ user's files

BROKEN = {
    "syntax": ("import casadi as ca\n\ndef build(:\n    pass\n", 3, "SyntaxError"),
    "import": ("import numpy\nimport flatmpc_no_such_package_xyz\n", 2, "ModuleNotFoundError"),
    "build_raises": ("def helper():\n    raise ValueError('mass must be positive')\n\n\ndef build():\n"
                     "    return helper()\n", 2, "ValueError: mass must be positive"),
    "scenario_raises": (MODEL_SRC_NO_D.replace("def scenario() -> Scenario:\n",
                                               "def scenario() -> Scenario:\n    1 / 0\n"), None, "ZeroDivisionError"),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_error_in_the_users_model_file(tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str) -> None:
    body, line, what = BROKEN[case]
    path = write_model(tmp_path, body, f"broken_{case}.py")
    if line is None:  # the line of `1 / 0` in scenario()
        line = body.splitlines().index("    1 / 0") + 1
    for cmd in (["simulate", "--model", str(path), "--duration", "0.1"], ["derive", str(path)]):
        code, _, err = run_cli(capsys, *cmd)
        assert code == 1
        assert_one_line(err, f"{path.resolve()}:{line}", what)
    with pytest.raises(ConfigurationError, match=f"{path.name}:{line}"):
        load_model(path)
    with pytest.raises(Exception) as info:  # --debug: the original exception and its traceback
        main(["simulate", "--model", str(path), "--duration", "0.1", "--debug"])
    assert not isinstance(info.value, SystemExit)


def test_missing_road_file_and_model(tmp_path: Path, capsys: pytest.CaptureFixture[str], model: Path) -> None:
    code, _, err = run_cli(capsys, "simulate", "--model", str(write_model(tmp_path, MODEL_SRC)), "--road",
                           f"csv:{tmp_path / 'nope.csv'}", "--duration", "0.1")
    assert code == 1
    assert_one_line(err, "nope.csv")
    code, _, err = run_cli(capsys, "simulate", "--model", str(tmp_path / "nope.py"))
    assert code == 2
    assert_one_line(err, "nope.py")
    from flatmpc.roads.csv_road import CSVRoad

    with pytest.raises(MissingFileError):
        CSVRoad.from_csv(tmp_path / "nope.csv")
    (tmp_path / "nan.csv").write_text("t,z\n" + "".join(f"{i * 0.1},{'nan' if i == 5 else 0.0}\n" for i in range(20)))
    with pytest.raises(ConfigurationError, match=r"row 7 .* non-finite"):
        CSVRoad.from_csv(tmp_path / "nan.csv")


def test_nan_constant_and_parameter_in_a_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    const = write_model(tmp_path, MODEL_SRC_NO_D.replace("b * u - k * p", "b * u - k * p * float('nan')"), "c.py")
    param = write_model(tmp_path, MODEL_SRC_NO_D.replace('Parameter(k, 3.0,', 'Parameter(k, float("inf"),'), "p.py")
    for path, needle in ((const, "holds the constant nan"), (param, "must be finite")):
        for cmd in (["derive", str(path)], ["simulate", "--model", str(path), "--duration", "0.1"]):
            code, out, err = run_cli(capsys, *cmd)
            assert code == 1 and "FAILED" not in out
            assert_one_line(err, needle)
    system = load_model(write_model(tmp_path, MODEL_SRC_NO_D, "ok.py")).system
    with pytest.raises(ConfigurationError, match="'k' must be finite"):
        system.params(k=float("nan"))


# ------------------------------------------------------------------------------------------ outputs


def test_output_is_checked_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str], model: Path) -> None:
    (tmp_path / "f").write_text("not a folder")
    t0 = time.perf_counter()
    code, out, err = run_cli(capsys, "simulate", "--model", str(model), "--out", str(tmp_path / "f"))
    assert code == 1 and out == ""  # no simulation ran, nothing printed on stdout
    assert_one_line(err, "is not a folder")
    assert time.perf_counter() - t0 < 5
    d = tmp_path / "d"
    (d / "bent_spring_mpc-df_zero.csv").mkdir(parents=True)  # the CSV target is a folder
    code, out, err = run_cli(capsys, "simulate", "--model", str(model), "--controller", "mpc-df", "--out", str(d))
    assert code == 1 and "wall" not in out
    assert_one_line(err, "is a folder")
    assert sorted(p.name for p in d.iterdir()) == ["bent_spring_mpc-df_zero.csv"]  # no npz without its CSV


@pytest.mark.parametrize("argv", [["compare", "--controllers", "passive", "--out", "{file}"],
                                  ["bench", "--controllers", "passive", "--json", "{dir}"],
                                  ["bench", "--scaling", "--png", "{dir}"],
                                  ["reproduce", "--duration", "0.05", "--out", "{file}"]])
def test_other_commands_check_outputs_first(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list) -> None:
    (tmp_path / "file").write_text("x")
    (tmp_path / "dir").mkdir()
    args = [a.format(file=tmp_path / "file", dir=tmp_path / "dir") for a in argv]
    code, out, err = run_cli(capsys, *args)
    assert code == 1 and len(out.splitlines()) <= 1  # refused before any run (reproduce prints its title)
    assert_one_line(err, "FileError")
    assert (tmp_path / "file").read_text() == "x" and list((tmp_path / "dir").iterdir()) == []


def test_divergence_at_step_zero_writes_both_finite_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d"
    code, _, err = run_cli(capsys, "simulate", "--controller", "lqr", "--ts", "0.5", "--duration", "1",
                           "--out", str(out))
    assert code == 1
    assert_one_line(err, "DivergenceError")
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"quarter_car_lqr_paper_diverged{s}" for s in (".csv", ".json", ".npz")]
    for suffix in (".npz", ".csv"):
        r = SimulationResult.load(out / f"quarter_car_lqr_paper_diverged{suffix}")
        assert r.n_steps == 0 and np.isfinite(r.x).all()
    assert "nan" not in (out / "quarter_car_lqr_paper_diverged.csv").read_text().lower()
    json.loads((out / "quarter_car_lqr_paper_diverged.json").read_text())


def test_huge_duration_is_refused_with_the_estimate(capsys: pytest.CaptureFixture[str], model: Path) -> None:
    code, _, err = run_cli(capsys, "simulate", "--model", str(model), "--duration", "1e9")
    assert code == 2  # refused before any work, as plan --points and a sweep too large (flatmpc.cli)
    assert_one_line(err, "would need about", "nothing was allocated")


def test_inner_loop_hold_with_a_non_flat_controller(capsys: pytest.CaptureFixture[str], model: Path) -> None:
    code, _, err = run_cli(capsys, "simulate", "--model", str(model), "--controller", "passive",
                           "--input-hold", "inner_loop", "--duration", "0.1")
    assert code == 2  # flags that do not go together: a usage error, as in every command (flatmpc.cli)
    assert_one_line(err, "--input-hold inner_loop", "passive")
    code, out, _ = run_cli(capsys, "simulate", "--controller", "passive", "--duration", "0.1")  # scenario: inner_loop
    assert code == 0 and "input hold zoh" in out  # the hold actually used is printed


def test_baselines_run_on_a_model_whose_output_is_not_flat(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_model(tmp_path, MODEL_SRC_NO_D.replace("flat_output=[p]", "flat_output=[w]"), "not_flat.py")
    for ctrl in ("passive", "lqr"):
        code, _, err = run_cli(capsys, "simulate", "--model", str(path), "--controller", ctrl, "--duration", "0.2")
        assert code == 0, err
    code, _, err = run_cli(capsys, "simulate", "--model", str(path), "--controller", "mpc-df", "--duration", "0.2")
    assert code == 1
    assert_one_line(err, "NotFlatError")


def test_maps_of_another_system_are_refused(tmp_path: Path) -> None:
    a = load_model(write_model(tmp_path, MODEL_SRC_NO_D, "a.py"))
    b = load_model(write_model(tmp_path, MODEL_SRC_NO_D, "b.py"))  # same model, built twice: other symbols
    qc = load_model("quarter_car")
    for other, needle in ((derive_flatness(b.system), "other symbols"), (derive_flatness(qc.system), "belong to")):
        for name in ("mpc-df", "nmpc-sqp", "dfff"):
            with pytest.raises(ConfigurationError, match=needle):
                make_controller(name, a.system, other, a.scenario)


# ------------------------------------------------------------------------------------------ API values


@pytest.mark.parametrize("field, value", [("Ts", None), ("Ts", float("nan")), ("duration", "5"), ("Np", float("nan")),
                                          ("Np", float("inf")), ("Np", 2.5), ("dfff_bandwidth", -1.0)])
def test_scenario_values(field: str, value: object) -> None:
    with pytest.raises(ConfigurationError, match=f"Scenario.{field}"):
        Scenario(cost=CostWeights(Q={}, R=1.0), **{field: value})


# ------------------------------------------------------------------------------------------ processes


def _env(tmp_path: Path) -> dict[str, str]:
    env = {**os.environ, "FLATMPC_CACHE_DIR": os.environ.get("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))}
    env.pop("FLATMPC_DEBUG", None)
    return env


def test_closed_stdout_ends_quietly(tmp_path: Path, model: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "flatmpc", "simulate", "--model", str(model), "--duration", "0.2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(tmp_path))
    assert proc.stdout is not None and proc.stderr is not None
    # the reader gone before the first line (like `| head -0`): reading one line first raced with the run, which
    # can write all of its output into the pipe's buffer before the reader closes it, and then exits 0
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 1
    assert "Traceback" not in err and "BrokenPipe" not in err


@pytest.mark.slow
def test_ctrl_c_during_a_run(tmp_path: Path, model: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "flatmpc", "simulate", "--model", str(model), "--controller", "nmpc-ipopt",
         "--duration", "200", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(tmp_path), text=True,
        # a runner started in the background (nohup ... &) ignores SIGINT, and a child inherits that: Python
        # then installs no KeyboardInterrupt handler and the signal below would be lost
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    time.sleep(8)  # startup (imports, derivation, build) and part of the run
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr
    ours = [line for line in stderr.splitlines() if line.startswith("flatmpc")]  # IPOPT may warn on its own
    assert len(ours) == 1 and "interrupted" in ours[0], stderr
    leftovers = list(out.iterdir()) if out.exists() else []
    assert leftovers == []  # interrupted before the files: none, and no temporary one


def test_a_message_that_names_its_command_is_not_prefixed_twice(tmp_path, capsys) -> None:
    """The export's refusal starts with "flatmpc export:"; the CLI's line says the command once."""
    from pathlib import Path

    motor = str(Path(__file__).with_name("natural_models") / "tanh_motor.py")
    assert main(["export", motor, "--out", str(tmp_path / "x"), "--set", "disturbance_model=preview"]) == 1
    err = capsys.readouterr().err
    assert_one_line(err, "flatmpc export: error: ConfigurationError: mpc-df has QP rows")
    assert err.count("flatmpc export:") == 1, err
