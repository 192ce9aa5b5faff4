"""A start on the singular set of the decoupling, where no linear law moves the plant (input_guard.regular_side).

Our own propeller carriage (thrust kT n|n|, tanh rail friction, flat output the position, relative degree 3)
at rest has n = 0, where the decoupling 2 kT |n| / (m J) vanishes and the input map is 0/0; the plant's LQR
there has no thrust to act through. MPC-DF (the Python step and the C step) and DF-FF applied the last input
(0) on every step and the carriage never moved. Now the input map's request just off the set (n moved by
1e-6 of its range), clipped to the torque limit, spins the propeller up and the flat law takes over: the
carriage reaches its 5 m setpoint on a few replaced steps (the Python step ends 1.1 cm short, held by the
Coulomb friction; the C step, whose plans differ from the Python step's beside the singular set, overshoots
and ends 29 cm beyond it at 12 s, since reversing the thrust crosses n = 0 again; DF-FF crosses it on 13
steps). Without finite input limits that request is unbounded and is not applied
(test_trial6_replaced_input.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.experiment import Experiment
from flatmpc.model_loader import load_model

_MODEL = '''
import casadi as ca
from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal


def build():
    x, v, n, tau = (ca.SX.sym(s) for s in ("x", "v", "n", "tau"))
    m, kT, Fc, vs, c, J, kQ = (ca.SX.sym(s) for s in ("m", "kT", "Fc", "vs", "c", "J", "kQ"))
    return FlatSystem(
        name="thrust_carriage",
        states=[Signal(x, "m", "position", (-5.0, 15.0)), Signal(v, "m/s", "speed", (-3.0, 3.0)),
                Signal(n, "rev/s", "propeller speed", (-80.0, 80.0))],
        inputs=[Signal(tau, "N m", "motor torque", (-5.0, 5.0), limits=(-1.5, 1.5))],
        parameters=[Parameter(m, 40.0, "kg"), Parameter(kT, 0.04, "N s^2"), Parameter(Fc, 3.0, "N"),
                    Parameter(vs, 0.05, "m/s"), Parameter(c, 1.5, "N s/m"), Parameter(J, 0.012, "kg m^2"),
                    Parameter(kQ, 0.0015, "N m s^2")],
        dynamics=[v, (kT * n * ca.fabs(n) - Fc * ca.tanh(v / vs) - c * v) / m, (tau - kQ * n * ca.fabs(n)) / J],
        flat_output=[x],
        output_names=["pos"],
    )


def scenario():
    from flatmpc.references import Setpoint
    return Scenario(cost=CostWeights(Q={"x": 10.0, "v": 1.0, "n": 1e-3}, R=1.0), Ts=0.05, Np=20,
                    duration=12.0, x0={"x": 0.0, "v": 0.0, "n": 0.0}, road="zero",
                    reference=Setpoint({"pos": [(0.0, 0.0), (0.5, 5.0)]}, transition=8.0))
'''


@pytest.fixture(scope="module")
def model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("carriage") / "thrust_carriage.py"
    p.write_text(_MODEL)
    return p


def _replaced(c: object) -> int:
    return len({e.step for e in c.events if e.kind in ("singular", "nonfinite_u", "fallback")})


@pytest.mark.parametrize(("controller", "opts", "most_replaced"), [
    ("mpc-df", {"engine": "python"}, 4),
    pytest.param("mpc-df", {"engine": "c"}, 4, marks=[pytest.mark.compiled, pytest.mark.slow]),  # its compile: 9 s
    ("dfff", {}, 20),
])
def test_the_carriage_leaves_its_singular_start(model_file: Path, controller: str, opts: dict,
                                                most_replaced: int) -> None:
    exp = Experiment.from_model(str(model_file))
    c = exp.make_controller(controller, **opts)
    r = exp.run(c)
    assert np.all(np.isfinite(r.x)) and np.all(np.abs(r.u) <= 1.5 + 1e-9)
    assert np.max(np.abs(r.x[:, 2])) > 1.0  # the propeller spun up
    assert np.min(np.abs(r.x[:, 0] - 5.0)) < 0.02 and np.all(r.x[:, 0] > -0.01)  # it got there, forward
    assert 1 <= _replaced(c) <= most_replaced, [(e.step, e.kind) for e in c.events]
    assert any("just off the singular set" in e.message for e in c.events) or controller == "dfff"


def test_regular_side_needs_finite_limits_and_a_finite_request(model_file: Path) -> None:
    from flatmpc.controllers.input_guard import NUDGE_REL, InputGuard
    from flatmpc.flatness import derive_flatness

    sys_ = load_model(str(model_file)).system
    maps = derive_flatness(sys_)
    x0, v, dbar, out = np.zeros(3), np.array([2.0]), np.zeros(0), np.zeros(1)
    g = InputGuard(sys_, maps, np.array([-1.5]), np.array([1.5]), "t")
    assert g.singular(x0, np.zeros(1), dbar)
    assert g.regular_side(x0, v, dbar, out) == 3  # the propeller speed moved
    # n' = m x''' / (2 kT |n|) with |n| = 1e-6 of 160 rev/s: far beyond the limit, in the law's direction
    n = NUDGE_REL * 160.0
    assert out[0] == pytest.approx(0.012 * 40.0 * 2.0 / (2 * 0.04 * n) + 0.0015 * n * n, rel=1e-6)
    out[:] = 7.0
    assert g.regular_side(x0, np.array([np.nan]), dbar, out) == 0 and out[0] == 7.0
    free = InputGuard(sys_, maps, np.array([-np.inf]), np.array([np.inf]), "t")
    assert free.regular_side(x0, v, dbar, out) == 0 and out[0] == 7.0


def test_derive_says_the_state_maps_linearization_at_the_start_is_singular(model_file: Path) -> None:
    """At rest (n = 0) to_flat's Jacobian is singular: the printed dx/dz (entries of 1e15) is rounding's, and the
    summary says so; at a regular point it says nothing."""
    from flatmpc.flatness import derive_flatness
    from flatmpc.flatness.summary import render_summary

    maps = derive_flatness(load_model(str(model_file)).system)
    assert "singular to rounding" in render_summary(maps, np.zeros(3), "the start")
    assert "singular to rounding" not in render_summary(maps, np.array([0.0, 0.5, 20.0]), "a cruise")
