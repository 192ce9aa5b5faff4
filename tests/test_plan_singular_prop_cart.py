"""Plans through singular points of the maps (tests/natural_models/prop_cart.py: decoupling 2 kT |n| / (m J)).

The propeller carriage's rest-to-rest polynomial reverses the thrust mid-motion with a nonzero
thrust rate, where the torque grows as 1 / sqrt(|t - t_c|): the dense check must see it whatever
its sampling, and see the bounded limit at the rest ends (n = 0 there too). The planners must
not return a plan that needs more torque there than the limit, nor call a duration infeasible
that the polynomial plans within the limits.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from flatmpc import derive_flatness
from flatmpc.references import plan_minimum_time, plan_optimal, plan_point_to_point
from flatmpc.references.min_time import point_to_point_minimum_duration
from flatmpc.references.optimal import PlanInfeasibleError, PlanSetup
from flatmpc.references.singular import singular_points, singular_samples

HERE = Path(__file__).parent


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, HERE / "natural_models" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def cart():
    mod = _load("prop_cart")
    return derive_flatness(mod.build()), mod.scenario()


def test_check_sees_the_torque_at_a_thrust_reversal_whatever_the_sampling(cart):
    maps, _ = cart
    plan = plan_point_to_point(maps, {"pos": 0.0}, {"pos": 5.0}, 8.0)
    for n in (100, 200, 201, 2000):
        found = plan.check(n_per_motion=n)
        assert [v.signal for v in found] == ["tau"]
        assert found[0].value < -50.0  # 1.44 N m at most on the samples alone
        assert abs(found[0].t_worst - 4.3034) < 2e-3
    t = np.linspace(0.0, 8.0, 801)
    assert np.all(np.abs(plan.u(t)) <= 2.0)  # what a sampled check alone saw


def test_rest_ends_are_approached_to_their_bounded_limit(cart):
    maps, _ = cart
    plan = plan_point_to_point(maps, {"pos": 0.0}, {"pos": 5.0}, 8.0)
    times = plan.sample_times()
    X, U = plan.state_input(times)
    tc, _ = singular_points(plan, times, X, U, plan._plan_dbar, plan._plan_p)
    assert np.min(np.abs(tc - 0.0)) < 1e-6 and np.min(np.abs(tc - 8.0)) < 1e-5 and np.min(np.abs(tc - 4.3034)) < 1e-3
    extra = singular_samples(plan, times, X, U, plan._plan_dbar, plan._plan_p)
    near0 = extra[(extra > 0.0) & (extra < 1e-5)]
    assert near0.size >= 3
    tau = plan.u(near0)[:, 0]
    assert np.all(np.isfinite(tau)) and np.allclose(tau, 0.22643, rtol=2e-3)  # tau(0+), not the 0/0 at t = 0


@pytest.mark.slow  # a minimum-time search over the limits: 7-14 s
def test_a_slow_polynomial_is_within_the_limits_and_is_the_planners_floor(cart):
    maps, sc = cart
    T_p = point_to_point_minimum_duration(maps, {"pos": 0.0}, {"pos": 5.0}, scenario=sc)
    assert T_p is not None and 30.0 < T_p < 60.0
    assert not plan_point_to_point(maps, {"pos": 0.0}, {"pos": 5.0}, T_p).check(scenario=sc)
    setup = PlanSetup.make(maps, {"pos": 0.0}, {"pos": 5.0}, 0.0, after="hold", start_input=None, end_input=None,
                           cost=None, scenario=sc, limits=None, basis="bspline", n_coefficients=20, degree=None,
                           n_intervals=None, p=None, dbar=None, box=None, where="test")
    poly = setup.polynomial(T_p)
    assert poly is not None and poly.feasible and poly.plan is not None
    assert setup.polynomial(8.0) is None
    plan = plan_optimal(maps, {"pos": 0.0}, {"pos": 5.0}, 1.25 * T_p, scenario=sc)
    assert not plan.check(scenario=sc)


@pytest.mark.slow
def test_min_time_and_optimal_on_the_cart_hold_the_torque(cart):
    maps, sc = cart
    lines: list[str] = []
    plan = plan_minimum_time(maps, {"pos": 0.0}, {"pos": 5.0}, scenario=sc, progress=lines.append)
    T_p = point_to_point_minimum_duration(maps, {"pos": 0.0}, {"pos": 5.0}, scenario=sc)
    assert plan.report.T <= T_p * (1 + 1e-9)
    assert not plan.check(scenario=sc)
    assert lines and all(line.startswith("T = ") for line in lines)
    if plan.report.T_infeasible is not None and plan.report.basis != "polynomial":
        assert any(b.signal == "tau" for b in plan.report.binding)  # what stopped the shorter plan is named
    with pytest.raises(PlanInfeasibleError) as err:
        plan_optimal(maps, {"pos": 0.0}, {"pos": 5.0}, 8.0, scenario=sc)
    assert err.value.T_min is not None and err.value.T_min <= 1.01 * T_p
    again = plan_optimal(maps, {"pos": 0.0}, {"pos": 5.0}, err.value.T_min, scenario=sc)
    assert not again.check(scenario=sc)


def test_no_singular_point_no_extra_sample():
    mod = _load("maglev")
    maps = derive_flatness(mod.build())
    plan = plan_point_to_point(maps, {"gap": 0.012}, {"gap": 0.01}, 0.1)
    times = plan.sample_times()
    X, U = plan.state_input(times)
    assert singular_samples(plan, times, X, U, plan._plan_dbar, plan._plan_p).size == 0


def test_a_start_within_the_limits_is_a_solution_without_ipopt():
    from planning_systems import build_double_integrator

    maps = derive_flatness(build_double_integrator())
    for free in (False, True):
        setup = PlanSetup.make(maps, {"p": 0.0}, {"p": 1.0}, 0.0, after="hold", start_input=None, end_input=None,
                               cost=None, scenario=None, limits=None, basis="bspline", n_coefficients=20, degree=None,
                               n_intervals=None, p=None, dbar=None, box=None, where="test", free_end_inputs=free)
        start = setup.solve(3.0, "feasibility", start_only=True)  # the polynomial projected on the basis
        assert start.feasible and start.status.startswith("the start point")
        assert np.max(np.abs(start.U[:, 0])) < 1.0 and abs(start.X[-1, 0] - 1.0) < 1e-9
        assert not setup.solve(1.0, "feasibility", start_only=True).feasible  # |u| 5.8 > 1 over 1 s
