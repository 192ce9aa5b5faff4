"""Optimal and minimum-time plans under limits (states, inputs, quantities), MIMO, waypoints, clear errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from planning_systems import build_double_integrator, build_linear_two_state, build_pendulum, build_two_carts

from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.flatness import derive_flatness
from flatmpc.references import (
    FlatTrajectory,
    PlanInfeasibleError,
    plan_minimum_time,
    plan_optimal,
    plan_point_to_point,
    plan_waypoints,
)
from flatmpc.scenario import CostWeights


@pytest.fixture(scope="module")
def dint():
    return derive_flatness(build_double_integrator())


@pytest.fixture(scope="module")
def pendulum():
    return derive_flatness(build_pendulum())


@pytest.fixture(scope="module")
def carts():
    return derive_flatness(build_two_carts())


def _dense(plan, n=4000):
    t = np.linspace(plan.t_start, plan.t_end, n)
    return (t, *plan.state_input(t))


@pytest.mark.parametrize("D", [1.0, pytest.param(4.0, marks=pytest.mark.slow)])
def test_minimum_time_of_the_double_integrator_is_bang_bang(dint, D):
    plan = plan_minimum_time(dint, {"p": 0.0}, {"p": D})
    T_bb = 2.0 * math.sqrt(D)
    assert T_bb <= plan.report.T <= 1.01 * T_bb
    assert plan.report.T_infeasible is not None and plan.report.T_infeasible < plan.report.T
    _, X, U = _dense(plan)
    assert np.max(np.abs(U)) <= 1.0 and plan.check() == []
    np.testing.assert_allclose(X[[0, -1]], [[0.0, 0.0], [D, 0.0]], atol=1e-7)
    bind = {(b.signal, b.side) for b in plan.report.binding}
    assert bind == {("u", "upper"), ("u", "lower")} and "input u at its upper limit 1" in str(plan.report)
    # v kept continuous (zero at the rest ends): longer, by about 1 / n_coefficients
    smooth = plan_minimum_time(dint, {"p": 0.0}, {"p": D}, free_end_inputs=False)
    assert plan.report.T < smooth.report.T < 1.1 * T_bb


def test_optimal_plan_respects_binding_state_and_input_limits(dint):
    free = plan_optimal(dint, {"p": 0.0}, {"p": 1.0}, T=3.0, limits={"u": (-10.0, 10.0)})
    assert np.max(np.abs(free.state_input(np.linspace(0, 3, 301))[0][:, 1])) > 0.45  # unlimited peak speed
    with pytest.raises(PlanInfeasibleError, match=r"vel cannot stay within \[-0.4, 0.4\].*T = 3.3"):
        plan_optimal(dint, {"p": 0.0}, {"p": 1.0}, T=3.0, limits={"vel": (-0.4, 0.4), "u": (-0.6, 0.6)})
    plan = plan_optimal(dint, {"p": 0.0}, {"p": 1.0}, T=3.6, limits={"vel": (-0.4, 0.4), "u": (-0.6, 0.6)})
    _, X, U = _dense(plan)
    assert np.max(np.abs(X[:, 1])) <= 0.4 and np.max(np.abs(U)) <= 0.6 and plan.check() == []
    assert "vel" in {b.signal for b in plan.report.binding}
    assert isinstance(plan, FlatTrajectory) and plan.report.kind == "optimal" and plan.motions == ((0.0, 3.6),)
    np.testing.assert_allclose(plan.z(np.array([-1.0, 0.0, 3.6, 9.0]))[:, 0], [0.0, 0.0, 1.0, 1.0], atol=1e-9)


@pytest.mark.slow  # over 4 s: the default run stays within its 3 minutes
def test_nonlinear_plan_with_a_quantity_limit_and_its_minimum_time(pendulum):
    p2p = plan_point_to_point(pendulum, {"angle": 0.0}, {"angle": 0.6}, T=0.5)
    assert {v.signal for v in p2p.check()} >= {"tau", "power"}  # a quantity limit is checked too
    with pytest.raises(PlanInfeasibleError) as info:
        plan_optimal(pendulum, {"angle": 0.0}, {"angle": 0.6}, T=0.5)
    err = info.value
    assert err.limit in ("power", "tau", "omega") and 0.5 < err.T_min < 0.7
    assert "shortest feasible duration is T = " in str(err) and "binds" in str(err)
    fastest = plan_minimum_time(pendulum, {"angle": 0.0}, {"angle": 0.6})  # the torque may step at the ends
    assert fastest.check() == [] and 0.9 * err.T_min < fastest.report.T < err.T_min
    _, X, U = _dense(fastest)
    power = U[:, 0] * X[:, 1]
    assert np.max(np.abs(U)) <= 3.0 and np.max(np.abs(power)) <= 2.0 and np.max(np.abs(X[:, 1])) <= 2.0
    weighted = plan_optimal(pendulum, {"angle": 0.0}, {"angle": 0.6}, T=1.5,
                            cost=CostWeights(Q={"theta": 10.0}, R=1e-3, quantities={"power": 1.0}), basis="poly",
                            n_coefficients=10)
    assert weighted.check() == [] and weighted.report.basis == "poly"


@pytest.mark.slow
def test_mimo_minimum_time(carts):
    plan = plan_minimum_time(carts, {"y1": 0.0, "y2": 0.5}, {"y1": 1.0, "y2": 1.0})
    assert plan.check() == [] and {b.signal for b in plan.report.binding} == {"F1", "F2"}
    Z = plan.z(np.array([plan.t_start, plan.t_end]))
    np.testing.assert_allclose(Z[:, [0, 2]], [[0.0, 0.5], [1.0, 1.0]], atol=1e-8)


def test_mimo_optimal_with_a_callable_cost(carts):
    plan = plan_optimal(carts, {"y1": 0.0, "y2": 0.5}, {"y1": 1.0, "y2": 1.0}, T=1.6,
                        cost=lambda x, u, v: u[0] ** 2 + u[1] ** 2)
    assert plan.check() == [] and plan.report.cost > 0
    _, _, U = _dense(plan)
    assert np.max(np.abs(U)) <= 2.0
    Z = plan.z(np.array([plan.t_start, plan.t_end]))
    np.testing.assert_allclose(Z[:, [0, 2]], [[0.0, 0.5], [1.0, 1.0]], atol=1e-8)


def _check_waypoints(plan, passes):
    h = 1e-7
    tj = plan.motions[1][0]
    Za, Va = plan.flat(tj - h)
    Zb, Vb = plan.flat(tj + h)
    np.testing.assert_allclose(Za, Zb, atol=1e-5)
    np.testing.assert_allclose(Va, Vb, atol=1e-4)
    np.testing.assert_allclose(plan.z(tj)[[0, 2]], [1.0, 1.0], atol=1e-8)
    if passes:
        assert abs(plan.z(tj)[1]) > 0.05  # passes through the waypoint moving
    else:
        assert np.max(np.abs(plan.z(tj)[[1, 3]])) < 1e-6  # stops there


WAYPOINTS = [{"y1": 0.0, "y2": 0.5}, {"y1": 1.0, "y2": 1.0}, {"y1": 1.5, "y2": 2.0}]


@pytest.mark.parametrize("kw", [{}, {"stop": True}, {"optimal": True}], ids=["through", "stop", "optimal"])
def test_waypoints_are_continuous_to_the_chains_order(carts, kw):
    plan = plan_waypoints(carts, WAYPOINTS, durations=[2.0, 3.0], **kw)
    _check_waypoints(plan, passes=not kw)
    if kw.get("optimal"):
        assert plan.check() == []
    assert plan.motions == ((0.0, 2.0), (2.0, 3.0)) and len(plan.report) == 2
    with pytest.raises(ConfigurationError, match="one duration per segment"):
        plan_waypoints(carts, WAYPOINTS, durations=[2.0])


@pytest.mark.slow
def test_waypoints_with_minimum_time_per_segment(carts):
    plan = plan_waypoints(carts, WAYPOINTS)
    _check_waypoints(plan, passes=False)
    assert plan.check() == [] and all(r.kind == "minimum_time" for r in plan.report)


def test_python_control_cost_case_with_a_state_limit():
    # python-control's test_flat_cost_constr: double integrator from x = (1, 0) to 0 in 10 s, cost on u
    maps = derive_flatness(build_linear_two_state())
    plan = plan_optimal(maps, np.array([1.0, 0.0]), np.array([0.0, 0.0]), T=10.0, start_input=[-1.0],
                        end_input=[0.0], after="continue", limits={"x2": (-0.1, 10.0)})
    X, U = plan.state_input(np.array([0.0, 10.0]))
    np.testing.assert_allclose(X, [[1.0, 0.0], [0.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(U[:, 0], [-1.0, 0.0], atol=1e-9)
    assert plan.check() == [] and np.min(_dense(plan)[1][:, 1]) >= -0.1


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"basis": "fourier"}, UnknownOptionError, "unknown plan basis 'fourier'"),
        ({"n_coefficients": 3}, ConfigurationError, "n_coefficients must be an integer >= 6"),
        ({"basis": "bspline", "degree": 1}, ConfigurationError, "degree must be an integer in"),
        ({"limits": {"nope": (0.0, 1.0)}}, UnknownOptionError, "'nope'"),
        ({"end": {"p": 30.0}}, ConfigurationError, "outside the verification box"),
        ({"limits": {"pos": (-1.0, 0.5)}}, PlanInfeasibleError, "end point itself has pos = 1"),
        ({"T": 0.0}, ConfigurationError, "T must be a finite duration > 0"),
    ],
)
def test_bad_optimal_input_is_a_flatmpc_error(dint, kwargs, error, match):
    args = {"start": {"p": 0.0}, "end": {"p": 1.0}, "T": 3.0, **kwargs}
    with pytest.raises(error, match=match):
        plan_optimal(dint, **args)


def test_tracking_measures_settling_from_the_start_of_the_whole_motion(dint):
    """A minimum-time plan is one motion of many spline pieces: settling is measured from the motion's start
    (0.5 s) with the band on its whole step, not from its last piece (it had been 2 % of that piece's move)."""
    from flatmpc.metrics.tracking import _output_changes

    plan = plan_minimum_time(dint, {"p": 0.0}, {"p": 1.0}, t0=0.5)
    bound = plan.bind(dint)
    assert len(bound.segments) > 1 and bound.motions == ((0.5, bound.motions[0][1]),)
    assert _output_changes(bound, [0], 0.0).tolist() == [0.5]


def test_a_binding_limit_of_a_dimensionless_signal_reads_without_a_unit():
    from flatmpc.references.plan_report import BindingLimit

    assert str(BindingLimit("u", "input", "upper", 1.0, 2.5, "limit", "1")) == \
        "input u at its upper limit 1 (t = 2.5 s)"
    assert str(BindingLimit("T", "state", "lower", 300.0, 1.0, "range", "K")) == \
        "state T at its lower verification range 300 K (t = 1 s)"
    from flatmpc.references.plan_limits import LimitViolation

    assert str(LimitViolation("u", "input", "1", 0.0, 1.0, 0.5, 0.7, 1.25, "limit")) == \
        "input u leaves [0, 1] at t = 0.5 s (worst 1.25 at t = 0.7 s) [limit]"
    assert str(LimitViolation("P", "input", "W", 0.0, 10.0, 0.5, 0.7, 12.5)) == \
        "input P leaves [0, 10] W at t = 0.5 s (worst 12.5 W at t = 0.7 s)"


def _hydraulic_press():
    """A cylinder of our own lifting 500 kg on a progressive spring through a sqrt-law valve (supply 150 bar)."""
    import casadi as ca

    from flatmpc.system import FlatSystem, Parameter, Signal

    y, w, p, u, FL = (ca.SX.sym(n) for n in ("y", "w", "p", "u", "F_L"))
    m, A, k1, k3, c, g, V0, beta, Kv, Kl, ps = (
        ca.SX.sym(n) for n in ("m", "A", "k1", "k3", "c", "g", "V0", "beta", "Kv", "Kl", "ps"))
    force = 1e5 * A * p - k1 * y - k3 * y**3 - m * g - c * w - FL
    flow = Kv * u * ca.sqrt(ps - p) - Kl * ca.sqrt(p) - A * w
    return FlatSystem(
        name="hydraulic_press",
        states=[Signal(y, "m", "rod position", (0.0, 0.3)), Signal(w, "m/s", "rod speed", (-0.6, 0.6)),
                Signal(p, "bar", "chamber pressure", (5.0, 145.0))],
        inputs=[Signal(u, "1", "valve opening", (-0.2, 1.2))],
        disturbances=[Signal(FL, "N", "load force", (-2000.0, 8000.0))],
        parameters=[Parameter(m, 500.0, "kg"), Parameter(A, 2.0e-3, "m^2"), Parameter(k1, 5.0e4, "N/m"),
                    Parameter(k3, 5.0e5, "N/m^3"), Parameter(c, 2000.0, "N s/m"), Parameter(g, 9.81, "m/s^2"),
                    Parameter(V0, 1.0e-4, "m^3"), Parameter(beta, 1.4e4, "bar"),
                    Parameter(Kv, 1.0e-4, "m^3/s/sqrt(bar)"), Parameter(Kl, 4.5e-5, "m^3/s/sqrt(bar)"),
                    Parameter(ps, 150.0, "bar")],
        dynamics=[w, force / m, beta / (V0 + A * y) * flow],
        flat_output=[y], output_names=["height"],
    )


def test_an_infeasible_plan_names_the_limit_that_binds_not_the_least_violations_worst():
    """A 10 cm lift in 0.3 s: the valve's opening binds (at the shortest feasible 0.52 s too), while the
    least-violation plan spreads its excess and leaves the pressure limit by 11 widths; the message and the
    error's limit name the valve (they had named the pressure)."""
    maps = derive_flatness(_hydraulic_press())
    with pytest.raises(PlanInfeasibleError, match=r"u cannot stay within its limit \(the least-violation plan") as e:
        plan_optimal(maps, {"height": 0.1}, {"height": 0.2}, T=0.3, limits={"u": (0.0, 1.0), "p": (0.0, 140.0)})
    assert e.value.limit == "u" and e.value.T_min > 0.3
