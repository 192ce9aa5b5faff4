"""A run whose controller never applied an input of its own fails on the command line.

A propeller carriage started at rest (thrust kT n|n|: the decoupling vanishes at n = 0) gave MPC-DF a
non-finite input on every step (the last input, 0, applied: the carriage never moved) and DF-FF a
singular decoupling on every step, and ``flatmpc simulate`` exited 0. Now such a run exits 1 with the
event kind and the remedy, as a run that fell back does. With its torque limit both now leave the singular
start (the input map's request just off it, clipped: test_singular_start_escape.py); without one (below)
that request is unbounded, nothing is applied but the last input, and the run still exits 1.
"""

from pathlib import Path

import pytest

from flatmpc.cli import main
from flatmpc.cli._replaced import replaced_input_warning
from flatmpc.controllers.base import ControllerEvent

_MODEL = '''
import casadi as ca
from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal

def build():
    x, v, n, tau = (ca.SX.sym(s) for s in ("x", "v", "n", "tau"))
    m, kT, Fc, vs, J, kQ = (ca.SX.sym(s) for s in ("m", "kT", "Fc", "vs", "J", "kQ"))
    return FlatSystem(
        name="prop_cart",
        states=[Signal(x, "m", "position", (-5.0, 15.0)), Signal(v, "m/s", "speed", (-3.0, 3.0)),
                Signal(n, "rev/s", "propeller speed", (-60.0, 60.0))],
        inputs=[Signal(tau, "N m", "motor torque", (-5.0, 5.0))],
        parameters=[Parameter(m, 50.0, "kg"), Parameter(kT, 0.05, "N s^2"), Parameter(Fc, 5.0, "N"),
                    Parameter(vs, 0.05, "m/s"), Parameter(J, 0.01, "kg m^2"), Parameter(kQ, 0.002, "N m s^2")],
        dynamics=[v, (kT * n * ca.fabs(n) - Fc * ca.tanh(v / vs)) / m, (tau - kQ * n * ca.fabs(n)) / J],
        flat_output=[x],
        output_names=["pos"],
    )

def scenario():
    from flatmpc.references import Setpoint
    return Scenario(cost=CostWeights(Q={"x": 10.0, "v": 1.0, "n": 1e-3}, R=1.0), Ts=0.05, Np=10,
                    duration=0.5, x0={"x": 0.0, "v": 0.0, "n": 0.0}, road="zero",
                    reference=Setpoint({"pos": 5.0}))
'''


def _event(step: int, kind: str) -> ControllerEvent:
    return ControllerEvent(step=step, time=0.05 * step, kind=kind, message=f"{kind} at step {step}.")


def test_share_over_ten_percent_is_named() -> None:
    events = [_event(k, "nonfinite_u") for k in range(5)] + [_event(k, "singular") for k in range(3, 8)]
    msg = replaced_input_warning("mpc-df", events, 20)
    assert msg is not None and "on 8 of 20 steps (40 %)" in msg
    assert "nonfinite_u (first at step 0" in msg and "singular (first at step 3" in msg


def test_share_at_or_below_ten_percent_is_none() -> None:
    assert replaced_input_warning("dfff", [_event(0, "singular"), _event(0, "nonfinite_u")], 10) is None
    assert replaced_input_warning("dfff", [_event(k, "saturated") for k in range(10)], 10) is None
    assert replaced_input_warning("dfff", [], 0) is None


@pytest.mark.parametrize(("controller", "says"), [
    ("mpc-df", "10 of 10 steps (100 %) fell back"),  # its fallback laws' input, not its own
    ("dfff", "the applied input was not the controller's own"),
])
def test_simulate_from_the_singular_start_exits_1(tmp_path: Path, controller: str, says: str,
                                                   capfd: pytest.CaptureFixture[str]) -> None:
    model = tmp_path / "prop_cart.py"
    model.write_text(_MODEL)
    rc = main(["simulate", "--model", str(model), "--controller", controller])
    err = capfd.readouterr().err
    assert rc == 1, err
    assert says in err, err
