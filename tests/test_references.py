"""References: Setpoint validation and binding, planned trajectories (math, limits, bad input), readers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from references_systems import build_cubic_valve

from flatmpc.errors import ConfigurationError, DimensionError, FlatMPCError, UnknownOptionError
from flatmpc.flatness import derive_flatness
from flatmpc.references import (
    FlatTrajectory,
    FunctionReference,
    HorizonReader,
    Setpoint,
    plan_point_to_point,
)


@pytest.fixture(scope="module")
def cubic():
    return derive_flatness(build_cubic_valve())


# ------------------------------------------------------------------------------ Setpoint
def test_constant_and_stepped_setpoints_are_chain_equilibria(cubic):
    b = Setpoint({"y": 1.5}).bind(cubic)
    z, v = b.flat(3.0)
    np.testing.assert_array_equal(z, [1.5, 0.0])
    np.testing.assert_array_equal(v, [0.0])
    assert b.constant
    # x_ref, u_ref through the maps hold the level: q' = 0 and s' = 0
    x, u = b.state_input(0.0)
    f = np.asarray(cubic.system.f(x, u, [0.0], cubic.system.p_default)).ravel()
    np.testing.assert_allclose(f, 0.0, atol=1e-12)
    # a disturbance inflow w is held by another state and input (x_ref at the current dbar)
    xw, uw = b.state_input(0.0, dbar=np.array([0.03, 0.0]))
    fw = np.asarray(cubic.system.f(xw, uw, [0.03], cubic.system.p_default)).ravel()
    np.testing.assert_allclose(fw, 0.0, atol=1e-12)
    assert xw[1] == pytest.approx(1.5) and xw[0] < x[0]

    s = Setpoint({"y": [(0.0, 1.0), (2.0, 2.0), (5.0, 1.5)]}).bind(cubic)
    Z, V = s.flat(np.array([-1.0, 0.0, 1.999, 2.0, 4.0, 5.0, 9.0]))
    np.testing.assert_array_equal(Z[:, 0], [1.0, 1.0, 1.0, 2.0, 2.0, 1.5, 1.5])
    assert np.all(Z[:, 1] == 0) and np.all(V == 0) and not s.constant
    assert s.constant_on(2.0, 4.9) and not s.constant_on(1.9, 2.0) and s.constant_on(5.0, 100.0)


@pytest.mark.parametrize(
    ("values", "match"),
    [
        ({"y": float("nan")}, r"Setpoint\['y'\].*finite"),
        ({"y": [(0.0, 1.0), (0.0, 2.0)]}, r"Setpoint\['y'\].*strictly increasing.*0 s then 0 s"),
        ({"y": [(1.0, 1.0), (0.5, 2.0)]}, r"strictly increasing"),
        ({"y": [(0.0, 1.0), (1.0, math.inf)]}, r"finite"),
        ({"y": "high"}, r"number or a list"),
        ({"y": []}, r"empty"),
        ({}, r"non-empty mapping"),
    ],
)
def test_setpoint_bad_input_names_the_argument(values, match):
    with pytest.raises(ConfigurationError, match=match):
        Setpoint(values)


def test_setpoint_names_are_checked_at_bind(cubic):
    with pytest.raises(UnknownOptionError, match=r"unknown flat output in Setpoint 'q'; valid: y"):
        Setpoint({"q": 1.0}).bind(cubic)
    with pytest.raises(ConfigurationError, match="transition"):
        Setpoint({"y": [(0.0, 1.0), (1.0, 2.0), (1.5, 1.0)]}, transition=1.0)
    with pytest.raises(ConfigurationError, match="transition"):
        Setpoint({"y": 1.0}, transition=-2.0)


def test_setpoint_with_transition_is_a_planned_trajectory(cubic):
    sp = Setpoint({"y": [(0.0, 1.0), (2.0, 2.0), (6.0, 1.5)]}, transition=2.0)
    b = sp.bind(cubic)
    assert isinstance(b, FlatTrajectory) and b.segments == ((2.0, 2.0), (6.0, 2.0))
    np.testing.assert_allclose(b.z(np.array([1.0, 2.0, 4.0, 5.0, 6.0, 8.0, 20.0]))[:, 0],
                               [1.0, 1.0, 2.0, 2.0, 2.0, 1.5, 1.5], atol=1e-12)
    assert "transition=2 s" in repr(sp)


# ------------------------------------------------------------------------------ planning
def test_point_to_point_matches_the_end_conditions_and_is_smooth(cubic):
    T, t0 = 2.0, 1.0
    tr = plan_point_to_point(cubic, {"y": 1.0}, {"y": 2.0}, T=T, t0=t0)
    Z, V = tr.flat(np.array([t0, t0 + T]))
    np.testing.assert_allclose(Z, [[1.0, 0.0], [2.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(V, 0.0, atol=1e-12)  # rest to rest: v continuous through the ends
    # z_1' = z_2 and z_2' = v along the motion (central differences of the polynomial)
    t = np.linspace(t0 + 0.01, t0 + T - 0.01, 50)
    h = 1e-5
    Zp, Zm = tr.z(t + h), tr.z(t - h)
    Zt, Vt = tr.flat(t)
    np.testing.assert_allclose((Zp[:, 0] - Zm[:, 0]) / (2 * h), Zt[:, 1], rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose((Zp[:, 1] - Zm[:, 1]) / (2 * h), Vt[:, 0], rtol=1e-6, atol=1e-7)
    # held outside the motion; a monotone rise for a rest-to-rest quintic... of degree 2r+1 = 5
    np.testing.assert_allclose(tr.z(np.array([0.0, 10.0]))[:, 0], [1.0, 2.0])
    assert np.all(np.diff(tr.z(np.linspace(t0, t0 + T, 200))[:, 0]) >= -1e-12)
    # the planned state and input satisfy the dynamics: flat_input(x_ref, u_ref) = v_ref
    X, U = tr.state_input(t)
    p = cubic.system.p_default
    v_back = np.array([float(cubic.flat_input(X[k], U[k], np.zeros(2), p)) for k in range(t.size)])
    np.testing.assert_allclose(v_back, Vt[:, 0], rtol=1e-9, atol=1e-12)


def test_plan_from_a_state_and_then(cubic):
    x_start = Setpoint({"y": 1.0}).bind(cubic).x(0.0)
    tr = plan_point_to_point(cubic, {"s": float(x_start[0]), "q": float(x_start[1])}, {"y": 1.5}, T=1.0)
    assert tr.z(0.0)[0] == pytest.approx(1.0, abs=1e-12) and tr.z(0.0)[1] == pytest.approx(0.0, abs=1e-9)
    tr2 = tr.then({"y": 1.2}, T=1.0, t0=3.0)
    np.testing.assert_allclose(tr2.z(np.array([1.0, 2.0, 3.0, 4.0, 9.0]))[:, 0], [1.5, 1.5, 1.5, 1.2, 1.2])
    assert tr2.t_start == 0.0 and tr2.t_end == 4.0
    with pytest.raises(ConfigurationError, match="t0 must be"):
        tr2.then({"y": 1.0}, T=1.0, t0=3.5)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"end": {"w": 2.0}}, UnknownOptionError, r"flat output in end 'w'"),
        ({"end": {"y": float("nan")}}, ConfigurationError, r"end\['y'\] must be a finite number"),
        ({"T": 0.0}, ConfigurationError, r"T must be a finite duration > 0"),
        ({"T": -1.0}, ConfigurationError, r"T must be a finite duration > 0"),
        ({"T": float("nan")}, ConfigurationError, r"T must be"),
        ({"t0": float("inf")}, ConfigurationError, r"t0 must be"),
        ({"end": {"y": 50.0}}, ConfigurationError, r"end \(y=50.*outside the verification box"),
        ({"start": {"y": 0.001}}, ConfigurationError, r"start \(y=0\.001.*outside the verification box"),
        ({"start": {"q": 1.0}}, UnknownOptionError, r"missing state in start 's'"),
        ({"start": np.zeros(3)}, DimensionError, r"start as a state must have shape \(2,\)"),
    ],
)
def test_plan_bad_input_is_a_flatmpc_error_naming_the_argument(cubic, kwargs, error, match):
    args = {"start": {"y": 1.0}, "end": {"y": 2.0}, "T": 2.0, **kwargs}
    with pytest.raises(error, match=match) as info:
        plan_point_to_point(cubic, **args)
    assert isinstance(info.value, FlatMPCError)


def test_check_reports_signal_and_time_of_a_violated_limit(cubic):
    fast = plan_point_to_point(cubic, {"y": 1.0}, {"y": 2.0}, T=1.0, t0=0.5)
    assert fast.check() == []  # inside the declared ranges (u in [0, 10] V)
    found = fast.check({"u": (0.0, 3.0), "s": (0.2, 2.0)})
    assert [v.signal for v in found] == ["u"]
    v = found[0]
    _, U = fast.state_input(np.linspace(0.5, 1.5, 400))
    assert v.value == pytest.approx(U[:, 0].max(), rel=1e-3) and v.value > 3.0
    assert 0.5 <= v.t_first <= v.t_worst <= 1.5 and v.kind == "input" and v.unit == "V"
    assert "input u leaves [0, 3] V at t = " in str(v)
    # a slower plan needs less input and stays inside
    assert plan_point_to_point(cubic, {"y": 1.0}, {"y": 2.0}, T=6.0, t0=0.5).check({"u": (0.0, 3.0)}) == []
    with pytest.raises(UnknownOptionError, match="signal in check"):
        fast.check({"nope": (0.0, 1.0)})
    with pytest.raises(ConfigurationError, match="lo <= hi"):
        fast.check({"u": (3.0, 0.0)})


# ------------------------------------------------------------------------------ readers
def test_horizon_reader_table_equals_direct_evaluation(cubic):
    tr = plan_point_to_point(cubic, {"y": 1.0}, {"y": 2.0}, T=2.0, t0=1.0)
    Ts = 0.05
    rd = HorizonReader(tr, Ts, np.arange(1, 21))
    rv = HorizonReader(tr, Ts, np.arange(20) + 0.5)
    assert rd._table is not None and rv._table is not None
    for k in range(0, 100):
        t = k * Ts
        rd.update(t)
        rv.update(t)
        Zd = tr.z(t + Ts * np.arange(1, 21))
        Vd = tr.v(t + Ts * (np.arange(20) + 0.5))
        np.testing.assert_allclose(rd.Z, Zd, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rv.V, Vd, rtol=1e-12, atol=1e-12)
    rd.update(0.0123)  # off the grid: evaluated directly
    np.testing.assert_allclose(rd.Z, tr.z(0.0123 + Ts * np.arange(1, 21)), rtol=1e-12, atol=1e-12)


def test_reader_skips_a_stepped_setpoint_between_its_steps(cubic):
    sp = Setpoint({"y": [(0.0, 1.0), (1.0, 2.0)]}).bind(cubic)
    rd = HorizonReader(sp, 0.1, np.arange(1, 4))
    changed = [rd.update(k * 0.1) for k in range(20)]
    assert changed[0] and sum(changed) <= 5  # the window crosses the step a few times only
    rd.update(0.75)
    np.testing.assert_array_equal(rd.Z[:, 0], [1.0, 1.0, 2.0])  # t = 0.85, 0.95, 1.05


def test_function_reference_checks_shapes(cubic):
    ok = FunctionReference(lambda t: (np.array([1.0 + t, 1.0]), np.array([0.0]))).bind(cubic)
    np.testing.assert_allclose(ok.z(2.0), [3.0, 1.0])
    with pytest.raises(DimensionError, match=r"returned shapes \(3,\)"):
        FunctionReference(lambda t: (np.zeros(3), np.zeros(1))).bind(cubic)
    with pytest.raises(ConfigurationError, match="callable"):
        FunctionReference(3.0)  # type: ignore[arg-type]


def test_check_takes_resolved_limits() -> None:
    """``plan.check(exp.limits)`` (a resolved Limits) checks its named limits, as the mapping does."""
    from flatmpc.experiment import Experiment
    from flatmpc.references import plan_point_to_point

    exp = Experiment.from_model("two_tank", limits={"h_lower": (0.0, 12.0)})
    tr = plan_point_to_point(exp.maps, {"h2": 10.0}, {"h2": 15.0}, 120.0)
    got = tr.check(exp.limits)
    assert [v.signal for v in got] == [v.signal for v in tr.check(dict(exp.limits.names))]
    assert any(v.signal == "h_lower" and v.hi == 12.0 for v in got), got


def test_a_plan_maps_its_states_and_inputs_at_the_disturbance_it_was_planned_at(cubic):
    """x, u and state_input of a plan made with dbar default to that dbar (as its check() does): at rest at the
    end the inflow w = 0.03 is held, with a smaller opening than at w = 0."""
    w = np.array([0.03, 0.0])
    plan = plan_point_to_point(cubic, {"y": 1.0}, {"y": 1.5}, T=4.0, dbar=w)
    x, u = plan.state_input(5.0)
    np.testing.assert_array_equal(x, plan.x(5.0, dbar=w))
    np.testing.assert_array_equal(u, plan.u(5.0, dbar=w))
    f = np.asarray(cubic.system.f(x, u, [0.03], cubic.system.p_default)).ravel()
    np.testing.assert_allclose(f, 0.0, atol=1e-12)
    assert x[0] < plan.x(5.0, dbar=np.zeros(2))[0]
