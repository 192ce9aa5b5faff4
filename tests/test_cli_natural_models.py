"""The commands on the tests' own natural-coordinate models: no raw CasADi error or console dump.

``derive``, ``plan``, ``simulate``, ``compare`` and ``bench`` on the models of
``tests/natural_models/`` (momentum outputs whose input cancels algebraically, a MIMO chain, tanh
friction, a levitation with a current branch) end with exit 0 or a one-line flatmpc error; nothing
CasADi prints (warnings, Newton dumps, "NaN detected") reaches the console.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from flatmpc.cli import main

MODELS = Path(__file__).with_name("natural_models")
NAMES = ("reaction_wheel", "wheel_motor", "isolation_stack", "two_actuator_chain", "tanh_motor", "maglev")
PLANS = {  # model -> (from, to, T)
    "reaction_wheel": ("h=0", "h=0.002", "1.0"),
    "tanh_motor": ("angle=0", "angle=3", "0.5"),
    "maglev": ("gap=0.012", "gap=0.008", "0.2"),
}


def _quiet(capfd: pytest.CaptureFixture[str]) -> str:
    out, err = capfd.readouterr()
    both = out + err
    for bad in ("CasADi -", "casadi/core", "Error in Function", "Traceback", "internal error", "NaN detected",
                "rootfinder process failed", "WARNING("):
        assert bad not in both, f"{bad!r} reached the console:\n{both[-3000:]}"
    return both


def _model(name: str) -> str:
    return str(MODELS / f"{name}.py")


@pytest.mark.parametrize("name", NAMES)
def test_derive(name: str, capfd: pytest.CaptureFixture[str]) -> None:
    assert main(["derive", _model(name), "--strict"]) == 0
    assert "PASSED" in _quiet(capfd)


def test_simulate_mpc_df_on_a_momentum_output(capfd: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--model", _model("reaction_wheel"), "--controller", "mpc-df", "--duration", "0.5"]) == 0
    _quiet(capfd)


@pytest.mark.parametrize("name", sorted(PLANS))
def test_plan(name: str, capfd: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    a, b, T = PLANS[name]
    assert main(["plan", _model(name), "--from", a, "--to", b, "--T", T, "--out", str(tmp_path)]) == 0
    _quiet(capfd)


def test_a_run_that_mostly_fell_back_exits_1_with_the_table_kept(capfd: pytest.CaptureFixture[str],
                                                                 tmp_path: Path) -> None:
    """MPC-DF on the voltage-driven reaction wheel with its 12 V limit (NMPC loses the pendulum too): the
    pendulum falls (inside or beyond the divergence limit): exit 1, one error line saying where; the log
    is kept."""
    code = main(["simulate", "--model", _model("wheel_motor"), "--controller", "mpc-df", "--out", str(tmp_path)])
    text = _quiet(capfd)
    assert code == 1
    err = [ln for ln in text.splitlines() if ln.startswith("flatmpc simulate: error:")]
    assert len(err) == 1 and ("left the operating region: theta" in err[0] or "diverged" in err[0]), err
    assert list(tmp_path.glob("*.npz"))  # the log is kept (up to the divergence, when it diverged)


def test_plan_too_fast_and_from_a_singular_start(capfd: pytest.CaptureFixture[str]) -> None:
    model = _model("maglev")
    assert main(["plan", model, "--from", "gap=0.012", "--to", "gap=0.008", "--T", "0.002"]) == 2
    text = _quiet(capfd)
    assert text.count("\n") == 1 and "is too fast" in text and "the shortest polynomial plan" in text
    code = main(["plan", model, "--from", "x=0.012", "--from", "v=0", "--from", "i=0", "--to", "gap=0.008",
                 "--T", "0.2"])
    text = _quiet(capfd)
    assert code == 2 and text.count("\n") == 1
    assert "singular point of the flatness maps" in text and "a larger box does not help" in text


def test_a_run_on_maps_that_failed_verification_warns(capfd: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    src = (MODELS / "maglev.py").read_text().replace('"coil current", (0.2, 2.5)', '"coil current", (-0.0125, 2.5)')
    model = tmp_path / "maglev_wide.py"
    model.write_text(src)
    assert main(["simulate", "--model", str(model), "--controller", "dfff", "--duration", "0.05"]) == 0
    text = _quiet(capfd)
    assert "warning: dfff runs on flatness maps of 'maglev' that failed their verification" in text
    assert "from_flat fails on" in text


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("controller", ["mpc-df", "dfff", "nmpc-ipopt"])
def test_simulate(name: str, controller: str, capfd: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--model", _model(name), "--controller", controller, "--duration", "0.3"]) in (0, 1)
    _quiet(capfd)


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_compare(name: str, capfd: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code = main(["compare", "--model", _model(name), "--duration", "0.1", "--no-plots", "--out", str(tmp_path)])
    assert code in (0, 1)
    _quiet(capfd)


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_bench(name: str, capfd: pytest.CaptureFixture[str]) -> None:
    code = main(["bench", "--model", _model(name), "--controllers", "mpc-df,dfff,nmpc-ipopt", "--steps", "20",
                 "--repeat", "1", "--warmup", "2"])
    assert code in (0, 1)
    _quiet(capfd)


def test_plan_at_a_constant_disturbance(capfd: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """--disturbance plans at a constant load (the plan's states, inputs and checks at it): at rest after the
    motion the motor holds tau_l = 0.02 N m with i = tau_l / Kt = 0.4 A; without it the plan says it is at 0."""
    import numpy as np

    argv = ["plan", _model("tanh_motor"), "--from", "angle=0", "--to", "angle=3", "--T", "0.5"]
    assert main([*argv, "--out", str(tmp_path / "none")]) == 0
    assert "planned at the constant disturbance tau_l = 0 N m (--disturbance NAME=VALUE" in _quiet(capfd)
    assert main([*argv, "--disturbance", "tau_l=0.02", "--out", str(tmp_path / "load")]) == 0
    assert "planned at the constant disturbance tau_l = 0.02 N m\n" in _quiet(capfd)
    end = {}
    for case in ("none", "load"):
        data = np.genfromtxt(tmp_path / case / "tanh_motor_plan.csv", delimiter=",", names=True)
        end[case] = float(data["i"][-1])
    assert end["none"] == pytest.approx(0.0, abs=1e-9) and end["load"] == pytest.approx(0.4, rel=1e-9)
    assert main([*argv, "--disturbance", "load=1"]) == 2
    assert "unknown disturbance in --disturbance 'load'; valid: tau_l" in _quiet(capfd)
