"""DF-FF (flatness-based pole placement): gains, the quarter car over the paper's road, MIMO, divergence."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flatmpc.controllers.dfff import DFFFController, DFFFOptions, chain_gains, make_dfff
from flatmpc.controllers.registry import make_controller
from flatmpc.errors import ConfigurationError, DimensionError, DivergenceError, UnknownOptionError
from flatmpc.references import FunctionReference
from flatmpc.roads import make_road
from flatmpc.simulation import SimulationOptions, simulate

MS, MU = 216.75, 28.85


@pytest.fixture(scope="module")
def qc(loaded_model):
    return loaded_model("quarter_car")


@pytest.fixture(scope="module")
def qc_maps(derived_maps):
    return derived_maps("quarter_car")


@pytest.fixture(scope="module")
def paper_road():
    return make_road("paper")


# ------------------------------------------------------------------------------ gains
def test_bandwidth_gives_the_binomial_coefficients():
    w = 30.0
    K = chain_gains((4,), DFFFOptions(bandwidth=w))
    np.testing.assert_allclose(K, [[w**4, 4 * w**3, 6 * w**2, 4 * w]])


def test_poles_are_placed_per_output_block():
    opts = DFFFOptions(poles=(-3 + 2j, -3 - 2j, -5.0, -6.0, -7.0))
    K = chain_gains((2, 3), opts)
    np.testing.assert_allclose(K[0, :2], [13.0, 6.0])  # (s + 3)^2 + 4 = s^2 + 6 s + 13
    np.testing.assert_allclose(K[1, 2:], [210.0, 107.0, 18.0])  # (s+5)(s+6)(s+7)
    assert K[0, 2:].tolist() == [0, 0, 0] and K[1, :2].tolist() == [0, 0]


def test_gain_and_option_errors():
    with pytest.raises(DimensionError, match="expected 4 poles"):
        chain_gains((4,), DFFFOptions(poles=(-1.0, -2.0)))
    with pytest.raises(ConfigurationError, match="conjugation"):
        chain_gains((2, 2), DFFFOptions(poles=(-1 + 1j, -2.0, -1 - 1j, -3.0)))
    with pytest.raises(ConfigurationError, match="exactly one"):
        DFFFOptions()
    with pytest.raises(ConfigurationError, match="exactly one"):
        DFFFOptions(poles=(-1.0,), bandwidth=3.0)
    with pytest.raises(ConfigurationError, match="w > 0"):
        DFFFOptions(bandwidth=-3.0)
    with pytest.raises(ConfigurationError, match="expected a reference"):
        DFFFOptions(bandwidth=3.0, reference=42)  # type: ignore[arg-type]


def test_factory_uses_the_scenario_bandwidth_and_rejects_unknown_options(qc, qc_maps):
    ctrl = make_controller("dfff", qc.system, qc_maps, qc.scenario)
    assert ctrl.options.bandwidth == qc.scenario.dfff_bandwidth == 30.0
    assert ctrl.n_dbar_orders == 3 and ctrl.n_preview == 0
    by_poles = make_dfff(qc.system, qc_maps, qc.scenario, poles=(-10, -20, -30, -40))
    np.testing.assert_allclose(np.sort(by_poles.closed_loop_poles.real), [-40, -30, -20, -10], rtol=1e-9)
    with pytest.raises(UnknownOptionError, match="poles, bandwidth, reference, fast_mode"):
        make_dfff(qc.system, qc_maps, qc.scenario, solver="daqp")


# ------------------------------------------------------------------------------ quarter car, paper road
@pytest.fixture(scope="module")
def paper_runs(qc, qc_maps, paper_road):
    ctrl = make_controller("dfff", qc.system, qc_maps, qc.scenario)
    out = {}
    for hold in ("zoh", "inner_loop"):
        out[hold] = simulate(
            qc.system, ctrl, paper_road, 14.0, 0.005, options=SimulationOptions(input_hold=hold, maps=qc_maps)
        )
    return out


@pytest.mark.parametrize("hold", ["zoh", "inner_loop"])
def test_dfff_wheel_follows_road_and_chassis_follows_minus_mu_over_ms_zr(paper_runs, hold):
    """L = ms zs + mu zu -> 0 and L'' = kt (zr - zu) -> 0, so zu ~ zr and zs ~ -(mu/ms) zr.

    Tolerances. z(0) != 0 because zr'(0) = 0.019 m/s on the paper's road, so the first second
    is the chain's transient (four poles at -30 rad/s: t^3 e^(-30 t) is below 1e-9 after 1 s);
    we check the whole run loosely and t >= 1 s tightly. After the transient the only errors are:

    * zoh: u is held over Ts while the exactly linearizing u varies, so L'''' != v inside the
      step; this error is first order in Ts (the test below halves Ts and sees it halve).
      Measured at Ts = 5 ms: |zu - zr| <= 3.8e-5 m, |zs + (mu/ms) zr| <= 2.7e-4 m, i.e. 2 % of
      the chassis' 13 mm excursion; bounds 1e-4 m and 5e-4 m.
    * inner_loop: the linearization is exact inside the step; what is left is RK4's error on the
      80 rad/s wheel mode. Measured 2.6e-7 m for both; bound 2e-6 m.
    """
    res = paper_runs[hold]
    zr = res.disturbance("zr")
    zs, zu = res.state("zs"), res.state("zu")
    chassis_error = np.abs(zs + (MU / MS) * zr)
    tire = np.abs(zu - zr)
    late = res.t >= 1.0
    assert np.max(np.abs(zs)) > 0.0125  # the chassis does move, by mu/ms times the 10 cm bump
    assert np.max(tire) < 5e-4  # whole run, including the initial transient (paper's DF-FF: 5.5e-4 m)
    bound_tire, bound_chassis = (1e-4, 5e-4) if hold == "zoh" else (2e-6, 2e-6)
    assert np.max(tire[late]) < bound_tire
    assert np.max(chassis_error[late]) < bound_chassis


def test_dfff_zoh_error_is_first_order_in_Ts(qc, qc_maps, paper_road, paper_runs):
    ctrl = make_controller("dfff", qc.system, qc_maps, qc.scenario)
    fine = simulate(qc.system, ctrl, paper_road, 14.0, 0.0025)

    def err(res):
        late = res.t >= 1.0
        return np.max(np.abs(res.state("zu") - res.disturbance("zr"))[late])

    ratio = err(fine) / err(paper_runs["zoh"])
    assert 0.4 < ratio < 0.6  # measured 0.51


def test_inner_loop_logs_the_input_applied_at_the_sample(qc, qc_maps, paper_runs):
    res = paper_runs["inner_loop"]
    p = qc.system.p_default
    ks = np.arange(0, res.n_steps, 97)
    for k in ks:
        u = float(qc_maps.input_map(res.x[k], res.v[k], res.d[k].reshape(-1), p))
        # the inner loop samples d 1e-9 Ts inside the step (one-sided limits), hence not bit-equal
        assert res.u[k, 0] == pytest.approx(u, rel=1e-12, abs=1e-6)


def test_dfff_step_uses_the_compiled_function_and_sets_last_v(qc, qc_maps):
    ctrl = make_controller("dfff", qc.system, qc_maps, qc.scenario)
    x = np.array([0.01, -0.1, 0.02, 0.3])
    dbar = np.array([0.015, 0.2, -1.0])
    u = ctrl.step(0.0, x, dbar, np.zeros((0, 3)))
    z = np.array(qc_maps.to_flat(x, dbar, qc.system.p_default)).ravel()
    v = -ctrl.K @ z
    np.testing.assert_allclose(ctrl.last_v, v, rtol=1e-12)
    np.testing.assert_allclose(u, np.array(qc_maps.input_map(x, v, dbar, qc.system.p_default)).ravel(), rtol=1e-12)
    # the law closes the loop: flat_input(x, u) == v
    np.testing.assert_allclose(np.array(qc_maps.flat_input(x, u, dbar, qc.system.p_default)).ravel(), v, rtol=1e-9)


# ------------------------------------------------------------------------------ generic MIMO
def test_mimo_two_link_arm_inner_loop_is_the_exact_discrete_chain(loaded_model, derived_maps):
    """Computed torque with v held: the flat chains are double integrators with piecewise-constant v,
    which RK4 integrates exactly, so z_k = (Ad - Bd K)^k z_0 to rounding error."""
    arm = loaded_model("two_link_arm")
    maps = derived_maps("two_link_arm")
    ctrl = DFFFController(arm.system, maps, DFFFOptions(poles=(-3 + 2j, -3 - 2j, -5.0, -6.0)))
    res = simulate(arm.system, ctrl, None, 3.0, 0.01, x0=arm.scenario.x0,
                   options=SimulationOptions(input_hold="inner_loop", maps=maps))
    p = arm.system.p_default
    z = np.array([np.array(maps.to_flat(x, [], p)).ravel() for x in res.x])
    Ad, Bd = maps.brunovsky_discrete(0.01)
    F = Ad - Bd @ ctrl.K
    pred = [z[0]]
    for _ in range(res.n_steps):
        pred.append(F @ pred[-1])
    assert np.max(np.abs(z - np.array(pred))) < 1e-9
    assert np.max(np.abs(z[0])) > 0.25 and np.max(np.abs(res.x[-1])) < 1e-3  # regulated from q = (0.4, -0.3)
    # with u held instead, the arm still converges (gravity and coupling change inside the step)
    zoh = simulate(arm.system, ctrl, None, 3.0, 0.01, x0=arm.scenario.x0)
    assert np.max(np.abs(zoh.x[-1])) < 1e-3


def test_reference_tracking(loaded_model, derived_maps):
    """y_ref(t) = 0.2 sin(t) for both joints: z_ref = (y, y'), v_ref = y''."""
    arm = loaded_model("two_link_arm")
    maps = derived_maps("two_link_arm")

    def ref(t: float) -> tuple[np.ndarray, np.ndarray]:
        y, yd, ydd = 0.2 * np.sin(t), 0.2 * np.cos(t), -0.2 * np.sin(t)
        return np.array([y, yd, y, yd]), np.array([ydd, ydd])

    ctrl = DFFFController(arm.system, maps, DFFFOptions(bandwidth=10.0, reference=FunctionReference(ref)))
    res = simulate(arm.system, ctrl, None, 4.0, 0.005, x0={"q1": 0.0, "q2": 0.0, "w1": 0.2, "w2": 0.2},
                   options=SimulationOptions(input_hold="inner_loop", maps=maps))
    err = np.abs(res.state("q1") - 0.2 * np.sin(res.t)) + np.abs(res.state("q2") - 0.2 * np.sin(res.t))
    assert np.max(err) < 1e-4  # started on the reference; v_ref held over 5 ms is the only error (1e-5)
    bad = DFFFOptions(bandwidth=10.0, reference=FunctionReference(lambda t: (np.zeros(3), 0.0)))
    with pytest.raises(DimensionError, match="reference"):
        DFFFController(arm.system, maps, bad)


# ------------------------------------------------------------------------------ divergence
def test_unstable_poles_raise_divergence_error_with_the_log(qc, qc_maps, paper_road):
    ctrl = make_dfff(qc.system, qc_maps, qc.scenario, poles=(20.0, 20.0, 20.0, 20.0))
    with pytest.raises(DivergenceError) as info:
        simulate(qc.system, ctrl, paper_road, 14.0, 0.005)
    err = info.value
    msg = str(err)
    assert f"step {err.step}" in msg and "'dfff'" in msg and "limit" in msg
    assert err.controller == "dfff" and 10 < err.step < 2800
    res = err.result
    assert res.n_steps == err.step and res.x.shape == (err.step + 1, 4)
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.u))
    assert np.max(np.abs(res.x[-1])) > 1.0  # it was exploding, not stopped by a bug at the start


def test_a_rootfinder_input_map_works_in_dfff_and_the_inner_loop(qc, qc_maps):
    """A "nonlinear" input map (CasADi Newton rootfinder, MX) instead of the exact affine one."""
    import casadi as ca

    x, v, db, p, u = (ca.MX.sym(n, k) for n, k in (("x", 4), ("v", 1), ("dbar", 3), ("p", 7), ("u", 1)))
    g = ca.Function("g", [u, ca.vertcat(x, v, db, p)], [qc_maps.flat_input(x, u, db, p) - v])
    rf = ca.rootfinder("rf", "newton", g, {"abstol": 1e-6})
    imap = ca.Function("input_map_nl", [x, v, db, p], [rf(ca.MX(0), ca.vertcat(x, v, db, p))],
                       ["x", "v", "dbar", "p"], ["u"])
    nl_maps = dataclasses.replace(qc_maps, input_map=imap, input_map_kind="nonlinear")
    road = make_road("bump")
    for integrator in ("rk4", "cvodes"):
        runs = [
            simulate(qc.system, DFFFController(qc.system, mp, DFFFOptions(bandwidth=30.0)), road, 1.0, 0.005,
                     options=SimulationOptions(integrator=integrator, input_hold="inner_loop", maps=mp))
            for mp in (qc_maps, nl_maps)
        ]
        assert np.max(np.abs(runs[0].x)) > 1e-2  # the 5 cm bump (0.5 s to 0.9 s) moved the car
        np.testing.assert_allclose(runs[1].x, runs[0].x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(runs[1].u, runs[0].u, rtol=1e-9, atol=1e-6)


def test_poles_too_fast_for_the_sample_time_are_warned_with_the_stable_bound(qc, qc_maps):
    """The law is continuous-time: at Ts = 5 ms the paper's 20 rad/s samples a stable loop (no warning); 2000
    rad/s does not, and the warning's bound is where the sampled chain's spectral radius crosses 1."""
    sys_ = qc.system
    assert DFFFController(sys_, qc_maps, DFFFOptions(bandwidth=20.0)).sample_time_warning(0.005) is None
    fast = DFFFController(sys_, qc_maps, DFFFOptions(bandwidth=2000.0))
    text = fast.sample_time_warning(0.005)
    assert text is not None and "too fast for the sample time Ts = 0.005 s" in text, text
    bound = float(text.split("below about ")[1].split(" rad/s")[0])
    Ad, Bd = qc_maps.brunovsky_discrete(0.005)

    def radius(w: float) -> float:
        K = chain_gains(qc_maps.relative_degrees, DFFFOptions(bandwidth=w))
        return float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K))))

    assert radius(0.95 * bound) < 1.0 < radius(1.05 * bound)


def test_the_sampling_warning_names_the_edge_and_the_sampled_design_bandwidth(qc, qc_maps):
    """A bandwidth just past the bound is said to be at the edge of stability; the warning names bandwidth Ts =
    SAMPLED_DESIGN beside the bound (a law stable but far from its continuous design there)."""
    from flatmpc.controllers.dfff import SAMPLED_DESIGN

    sys_ = qc.system
    text = DFFFController(sys_, qc_maps, DFFFOptions(bandwidth=2000.0)).sample_time_warning(0.005)
    bound = float(text.split("below about ")[1].split(" rad/s")[0])
    assert "edge of stability" not in text and f"about {SAMPLED_DESIGN / 0.005:.3g} rad/s here" in text
    edge = DFFFController(sys_, qc_maps, DFFFOptions(bandwidth=1.02 * bound)).sample_time_warning(0.005)
    assert edge is not None and "(at the edge of stability)" in edge
