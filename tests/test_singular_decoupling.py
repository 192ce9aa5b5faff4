"""Singular decoupling matrices: found at derivation, caught at run time, never an inf/NaN input.

Own test systems (not bundled): y = x1 + 0.1 x1^3 (a nonlinear state map) with the input gain
cos(x1), singular at x1 = pi/2 inside the verification box, and a variant with gain x1, exactly
singular at x1 = 0.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.controllers.limits_support import InputGuard
from flatmpc.controllers.registry import make_controller
from flatmpc.errors import DivergenceError, SingularityError
from flatmpc.flatness import derive_flatness
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.simulation import SimulationOptions, simulate
from flatmpc.system import FlatSystem, Parameter, Signal


def singular_system(gain: str = "cos", x1_range: tuple[float, float] = (-0.2, 2.0)) -> FlatSystem:
    x1, x2, u, k = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u"), ca.SX.sym("k")
    b = ca.cos(x1) if gain == "cos" else x1
    return FlatSystem(
        name=f"singular_{gain}",
        states=[Signal(x1, "rad", range=x1_range), Signal(x2, "rad/s", range=(-2.0, 2.0))],
        inputs=[Signal(u, "N m", range=(-3.0, 3.0), limits=(-3.0, 3.0))],
        parameters=[Parameter(k, 1.0, "1/s^2")],
        dynamics=[x2, -k * ca.sin(x1) + b * u],
        flat_output=[x1 + 0.1 * x1**3],
        output_names=["y"],
    )


def test_derive_reports_the_singular_point_and_fails_verification():
    maps = derive_flatness(singular_system())
    ver = maps.verification
    assert ver.decoupling_varies
    assert ver.singular_point is not None
    assert ver.singular_point["x1"] == pytest.approx(math.pi / 2, abs=1e-6)
    assert ver.decoupling_ratio <= ver.singular_tol
    assert not ver.passed
    assert "singular point" in ver.message and "x1 = 1.5708" in ver.message
    text = maps.summary()
    assert "|dv/du|" in text and "ratio" in text and "SINGULAR" in text and "FAILED" in text


def test_box_without_the_singular_set_passes_with_its_ratio():
    maps = derive_flatness(singular_system(x1_range=(-0.2, 1.2)))
    ver = maps.verification
    assert ver.passed and ver.singular_point is None
    # |dv/du| = (1 + 0.3 x1^2) cos(x1): smallest at x1 = 1.2 in this box, largest near 0.37
    x = 1.2
    expected_min = (1 + 0.3 * x**2) * math.cos(x)
    assert ver.decoupling_min == pytest.approx(expected_min, rel=1e-6)
    assert 0 < ver.decoupling_ratio < 1


def test_guard_raises_singularity_error_outside_a_loop():
    system = singular_system()
    guard = InputGuard(system, derive_flatness(system), None, None, "test")
    guard.require_regular(np.array([0.3, 0.0]), np.zeros(1), np.zeros(0))  # regular: no error
    with pytest.raises(SingularityError) as e:
        guard.require_regular(np.array([math.pi / 2, 0.0]), np.zeros(1), np.zeros(0))
    assert e.value.point["x1"] == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("name", ["mpc-df", "dfff", "nmpc-ipopt"])
def test_closed_loop_next_to_the_singular_point_never_applies_inf_or_nan(name):
    system = singular_system()
    maps = derive_flatness(system)
    sc = Scenario(cost=CostWeights(Q={"x1": 10.0, "x2": 1.0}, R=0.1), Ts=0.02, duration=1.0, Np=10,
                  x0={"x1": math.pi / 2 - 1e-3, "x2": 0.0}, dfff_bandwidth=5.0)
    ctrl = make_controller(name, system, maps, sc)
    res = simulate(system, ctrl, None, sc.duration, sc.Ts, x0=sc.x0,
                   options=SimulationOptions(keep_going_on_divergence=True))
    assert np.all(np.isfinite(res.u[: res.n_steps]))
    assert np.all(np.abs(res.u) <= 3.0)
    kinds = {e.kind for e in res.events}
    # next to the singular point the input map asks for far more than the limits: the limit acts.
    # DF-FF saturates (an event); MPC-DF and NMPC carry the limit as a hard constraint, so their
    # optimum sits on it (no clip needed beyond rounding, which logs no event), or they clip/catch.
    on_limit = np.any(np.abs(np.abs(res.u[: res.n_steps]) - 3.0) <= 1e-6)
    caught = bool(kinds & {"clip", "saturated", "singular", "nonfinite", "nonfinite_u"})
    assert caught or (name != "dfff" and on_limit), (kinds, np.abs(res.u).max())


class _HeldV:
    """A flat controller that holds a given v (the simulator's inner loop applies input_map)."""

    name = "held-v"
    n_preview = 0
    n_dbar_orders = 1
    flat_input_hold = True

    def __init__(self, v: float, u: float = 0.0) -> None:
        self.v, self.u = np.array([v]), np.array([u])
        self.last_v = self.v
        self.last_status = StepStatus.OK
        self.events: list[ControllerEvent] = []

    def reset(self) -> None:
        self.events = []

    def step(self, t, x, dbar, preview):
        return self.u


def test_inner_loop_at_the_singular_point_holds_the_controllers_input():
    system = singular_system("linear", x1_range=(-1.0, 1.0))
    maps = derive_flatness(system)
    opts = SimulationOptions(input_hold="inner_loop", maps=maps)
    res = simulate(system, _HeldV(1.0), None, 0.1, 0.02, x0={"x1": 0.0}, options=opts)
    assert np.all(np.isfinite(res.u)) and any(e.kind == "singular" and "inner loop" in e.message for e in res.events)


def test_non_finite_v_is_divergence():
    system = singular_system(x1_range=(-0.2, 1.2))
    with pytest.raises(DivergenceError, match="non-finite auxiliary input v"):
        simulate(system, _HeldV(float("nan")), None, 0.1, 0.02, x0={"x1": 0.1})


@pytest.mark.parametrize("x1", [math.pi / 2, math.pi / 2 - 1e-9])
def test_mpc_df_compiled_step_checks_the_decoupling_at_the_singular_point(x1):
    """No limits, a nonlinear state map: MPC-DF's one-call step carries the decoupling screen; at
    (and next to) the singular point it must not trust it: a finite, safe u and an event."""
    from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions

    system = singular_system()
    maps = derive_flatness(system)
    ctrl = MPCDFController(system, maps, MPCDFOptions(Ts=0.02, Np=5, Q={"x1": 10.0, "x2": 1.0}, R=0.1))
    assert ctrl._nl_call is not None and ctrl._nl_call.screen is not None  # the screen is in the compiled call
    u = ctrl.step(0.0, np.array([x1, 0.3]), np.zeros(ctrl.n_dbar), np.zeros((0, ctrl.n_dbar)))
    assert np.all(np.isfinite(u))
    assert {e.kind for e in ctrl.events} & {"singular", "nonfinite_u"}
    assert ctrl.last_status == StepStatus.FALLBACK
    u2 = ctrl.step(0.02, np.array([0.3, 0.0]), np.zeros(ctrl.n_dbar), np.zeros((0, ctrl.n_dbar)))
    assert np.all(np.isfinite(u2)) and ctrl.last_status == StepStatus.OK  # away from it: regular, no event
