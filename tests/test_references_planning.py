"""Point-to-point planning with end states and end inputs (python-control's flatsys cases), flat derivatives
at the ends, and what follows T (hold / continue / end)."""

from __future__ import annotations

import numpy as np
import pytest
from planning_systems import build_linear_two_state
from references_systems import build_cubic_valve

from flatmpc.errors import ConfigurationError, FlatMPCError, UnknownOptionError
from flatmpc.flatness import derive_flatness
from flatmpc.references import PlanEndedError, plan_point_to_point

# python-control 0.10's flatsys_test.py: TestFlatSys.test_double_integrator / test_response, the
# linear system StateSpace([[-1, 1], [0, -2]], [[0], [1]], [[1, 0]], 0) from x = 0, u = 0
PC_CASES = [([1.0, 0.0], [0.0], 2.0), ([0.0, 1.0], [0.0], 3.0), ([1.0, 1.0], [1.0], 4.0)]
OWN_CASES = [([0.5, -2.0], [3.0], [2.0, 1.0], [-4.0], 1.5), ([-1.0, 1.0], [2.0], [1.0, -1.0], [0.5], 2.5)]


@pytest.fixture(scope="module")
def linear():
    return derive_flatness(build_linear_two_state())


def _plan(maps, x0, u0, xf, uf, T):
    return plan_point_to_point(maps, np.array(x0), np.array(xf), T, start_input=u0, end_input=uf, after="continue")


@pytest.mark.parametrize(("xf", "uf", "T"), PC_CASES)
def test_python_control_cases_match_all_four_end_conditions(linear, xf, uf, T):
    plan = _plan(linear, [0.0, 0.0], [0.0], xf, uf, T)
    X, U = plan.state_input(np.array([0.0, T]))
    np.testing.assert_allclose(X[0], [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(U[0], [0.0], atol=1e-9)
    np.testing.assert_allclose(X[1], xf, atol=1e-9)
    np.testing.assert_allclose(U[1], uf, atol=1e-9)


@pytest.mark.parametrize(("x0", "u0", "xf", "uf", "T"), OWN_CASES)
def test_own_end_conditions_and_the_dynamics(linear, x0, u0, xf, uf, T):
    plan = plan_point_to_point(linear, {"x1": x0[0], "x2": x0[1], "u": u0[0]},
                               {"x1": xf[0], "x2": xf[1], "u": uf[0]}, T, t0=0.5, after="continue")
    X, U = plan.state_input(np.array([0.5, 0.5 + T]))
    np.testing.assert_allclose(X, [x0, xf], atol=1e-9)
    np.testing.assert_allclose(U[:, 0], [u0[0], uf[0]], atol=1e-9)
    # the planned x, u satisfy x' = f(x, u): central differences of the mapped state
    t = np.linspace(0.6, 0.4 + T, 40)
    h = 1e-5
    dX = (plan.x(t + h) - plan.x(t - h)) / (2 * h)
    Xt, Ut = plan.state_input(t)
    f = np.column_stack([-Xt[:, 0] + Xt[:, 1], -2 * Xt[:, 1] + Ut[:, 0]])
    np.testing.assert_allclose(dX, f, atol=1e-6)


@pytest.mark.parametrize(("xf", "uf", "T"), [*PC_CASES, ([0.5, -0.5], [2.0], 2.5)])
def test_equals_python_control_point_to_point(linear, xf, uf, T):
    ct = pytest.importorskip("control")
    fs = pytest.importorskip("control.flatsys")
    sys = ct.StateSpace([[-1, 1], [0, -2]], [[0], [1]], [[1, 0]], 0)
    traj = fs.point_to_point(fs.LinearFlatSystem(sys), T, [0, 0], [0], xf, uf, basis=fs.PolyFamily(6))
    t = np.linspace(0.0, T, 60)
    xd, ud = traj.eval(t)
    X, U = _plan(linear, [0.0, 0.0], [0.0], xf, uf, T).state_input(t)
    np.testing.assert_allclose(X, xd.T, atol=1e-9)
    np.testing.assert_allclose(U, ud.T, atol=1e-9)


def test_an_end_in_motion_needs_a_stated_after(linear):
    with pytest.raises(ConfigurationError, match=r"end point is not at rest: y_d1 = -1.*after='continue'") as info:
        plan_point_to_point(linear, np.zeros(2), np.array([1.0, 0.0]), 2.0, start_input=[0.0], end_input=[0.0])
    assert getattr(info.value, "usage_error", False)
    # a state given without inputs has v = 0; x2 = 0 with x1 = 1 still moves (y' = -1)
    with pytest.raises(ConfigurationError, match="not at rest"):
        plan_point_to_point(linear, np.zeros(2), np.array([1.0, 0.0]), 2.0)
    with pytest.raises(ConfigurationError, match=r"start point is not at rest.*before t0"):
        plan_point_to_point(linear, {"y": 0.0, "y_d1": 1.0}, {"y": 1.0}, 2.0)
    # an equilibrium given as state and input is at rest: x = (1, 1), u = 2
    rest = plan_point_to_point(linear, np.zeros(2), np.array([1.0, 1.0]), 2.0, start_input=[0.0], end_input=[2.0])
    np.testing.assert_allclose(rest.u(10.0), [2.0], atol=1e-9)


def test_after_continue_follows_the_chain_with_the_last_v(linear):
    plan = _plan(linear, [0.0, 0.0], [0.0], [1.0, 0.0], [0.0], 2.0)  # ends at y = 1, y' = -1, v = 1
    Z, V = plan.flat(np.array([3.0, 4.0]))
    np.testing.assert_allclose(V[:, 0], 1.0, atol=1e-9)
    np.testing.assert_allclose(Z[:, 0], [1.0 - 1.0 + 0.5, 1.0 - 2.0 + 2.0], atol=1e-9)
    np.testing.assert_allclose(Z[:, 1], [0.0, 1.0], atol=1e-9)
    assert plan.varying_window() is None and not plan.constant_on(5.0, 6.0)
    assert "after='continue'" in repr(plan)


def test_after_end_refuses_reads_outside_the_plan(linear):
    plan = plan_point_to_point(linear, np.zeros(2), np.array([1.0, 0.0]), 2.0, start_input=[0.0], end_input=[0.0],
                               after="end")
    assert plan.z(1.0).shape == (2,)
    with pytest.raises(PlanEndedError, match=r"defined on \[0, 2\] s only.*t = 2.5"):
        plan.z(2.5)
    with pytest.raises(UnknownOptionError, match="after"):
        plan_point_to_point(linear, {"y": 0.0}, {"y": 1.0}, 2.0, after="stay")


def test_flat_derivatives_at_the_ends():
    maps = derive_flatness(build_cubic_valve())
    plan = plan_point_to_point(maps, {"y": 1.0}, {"y": 2.0, "y_d1": 0.1, "y_d2": -0.05}, 2.0, after="continue")
    Z, V = plan.flat(2.0)
    np.testing.assert_allclose([*Z, *V], [2.0, 0.1, -0.05], atol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"end": {"y": 1.0}, "end_input": [1.0]}, "inputs go with a state"),
        ({"end": {"x1": 1.0, "x2": 1.0, "u": 2.0}, "end_input": [2.0]}, "given twice"),
        ({"end": np.array([1.0, 1.0]), "end_input": [1.0, 2.0]}, r"end_input must have shape \(1,\)"),
        ({"end": np.array([1.0, 1.0]), "end_input": {"w": 2.0}}, "unknown input in end_input 'w'"),
        ({"end": np.array([1.0, 1.0]), "end_input": [float("nan")]}, "finite"),
    ],
)
def test_bad_end_inputs_name_the_argument(linear, kwargs, match):
    with pytest.raises(FlatMPCError, match=match):
        plan_point_to_point(linear, np.zeros(2), T=2.0, after="continue", **kwargs)
