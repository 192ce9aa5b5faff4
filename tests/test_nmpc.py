"""NMPC on the nonlinear model: agreement with MPC-DF, SQP vs IPOPT, status handling, options.

The quarter car (paper scenario: Ts = 5 ms, Np = 5, Q and R of ``models/quarter_car.py``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.nmpc import NMPCController, NMPCOptions, make_nmpc_ipopt, make_nmpc_sqp
from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.simulation.integrator import make_rk4

SEED = 20240611
BRYSON_QUANTITIES = {"chassis_acceleration": 1.0, "tire_deflection": 1.0 / 0.001**2,
                     "suspension_deflection": 1.0 / 0.1**2}


@pytest.fixture(scope="module")
def qc(loaded_model, derived_maps):
    m = loaded_model("quarter_car")
    return m.system, derived_maps("quarter_car"), m.scenario


def _random_states(system, n: int, rng: np.random.Generator, frac: float) -> np.ndarray:
    lo = np.array([s.range[0] for s in system.states])
    hi = np.array([s.range[1] for s in system.states])
    return frac * rng.uniform(lo, hi, size=(n, system.nx))


def _smooth_road(rng: np.random.Generator, Ts: float, Np: int) -> tuple[np.ndarray, np.ndarray]:
    """dbar = [zr, zr', zr''] at t and the Np preview rows for a random sinusoidal road."""
    a, w, ph = rng.uniform(0.002, 0.01), rng.uniform(2.0, 20.0), rng.uniform(0, 2 * np.pi)
    t = np.arange(Np + 1) * Ts
    d = np.column_stack([a * np.sin(w * t + ph), a * w * np.cos(w * t + ph), -a * w**2 * np.sin(w * t + ph)])
    return d[0].copy(), d[1:].copy()


def _mpc_df_plan_on_plant(system, maps, mpc, x, Ts, substeps):
    """MPC-DF's plan V applied to the nonlinear model with u_k = input_map(x_k, v_k) held over each step.

    This input sequence is feasible for NMPC's problem (same ZOH, same RK4), so NMPC's optimum
    cannot cost more. Returns U (nu, Np).
    """
    Np, nu = mpc.Np, system.nu
    V = np.asarray(mpc.ws.plan, dtype=float).reshape(Np, nu).T  # [v(k) ... v(k+Np-1)]
    F = make_rk4(system, Ts, substeps)
    U = np.zeros((nu, Np))
    xk = x.copy()
    zero_d = np.zeros((system.nd, 2 * substeps + 1))
    for k in range(Np):
        U[:, k] = np.asarray(maps.input_map(xk, V[:, k], np.zeros(maps.n_dbar), system.p_default)).ravel()
        xk = np.asarray(F(xk, U[:, k], zero_d, system.p_default)).ravel()
    return U


def test_first_input_and_cost_agree_with_mpc_df(qc):
    """No bound active (v unbounded for both), d = 0: MPC-DF and NMPC-IPOPT solve the same OCP.

    They differ only in what is held over a step: MPC-DF holds v (on the chain), NMPC holds u
    (on the nonlinear model), so NMPC's optimal v_0 = flat_input(x, u_0) sits a fraction of one
    plan step away from MPC-DF's: |dv_0| <~ c * max_k |v_{k+1} - v_k| along MPC-DF's plan. In u
    this is that change divided by the decoupling gain dv/du (6378 1/kg for the quarter car).
    Measured c on these samples: 0.66 .. 3.3 (the largest where the plan barely moves); the test
    uses c = 5 plus 1e-6 of |u| for the solvers' tolerances.
    """
    from flatmpc.controllers.mpc_df import make_mpc_df

    system, maps, sc = qc
    free = {"v_bounds": (-np.inf, np.inf)}
    mpc = make_mpc_df(system, maps, dataclasses.replace(sc, v_bounds=(-np.inf, np.inf)))
    nmpc = make_nmpc_ipopt(system, maps, sc, **free, warm_start=False)
    rng = np.random.default_rng(SEED)
    dbar = np.zeros(nmpc.n_dbar_orders * system.nd)
    preview = np.zeros((nmpc.n_preview, dbar.size))
    for x in _random_states(system, 8, rng, frac=0.1):
        mpc.reset()
        nmpc.reset()
        u_mpc = mpc.step(0.0, x, dbar[: maps.n_dbar], np.zeros((mpc.n_preview, maps.n_dbar))).copy()
        u_nmpc = nmpc.step(0.0, x, dbar, preview).copy()
        assert nmpc.last_status is StepStatus.OK, nmpc.last_return_status
        V = np.asarray(mpc.ws.plan, dtype=float)
        gain = abs(float(np.asarray(maps.decoupling(x, u_mpc, dbar[: maps.n_dbar], system.p_default)).ravel()[0]))
        tol = 5.0 * float(np.max(np.abs(np.diff(V)))) / gain + 1e-6 * abs(float(u_mpc[0]))
        err = float(np.max(np.abs(u_nmpc - u_mpc)))
        assert err <= tol, f"x={x}: |u_nmpc - u_mpcdf| = {err:.4g} N > derived tolerance {tol:.4g} N"
        # NMPC solves the exact problem: never worse than MPC-DF's plan on the nonlinear model
        U_mpc = _mpc_df_plan_on_plant(system, maps, mpc, x, sc.Ts, nmpc.options.substeps)
        np.testing.assert_allclose(U_mpc[:, 0], u_mpc, rtol=1e-9)
        J_mpc_on_plant = nmpc.evaluate(x, dbar, preview, U_mpc)
        assert nmpc.last_cost <= J_mpc_on_plant * (1 + 1e-9), (nmpc.last_cost, J_mpc_on_plant)


def test_quantity_weights_same_ocp_as_mpc_df(qc):
    """Quantity weights: NMPC's cost is the stage cost at its nodes, and MPC-DF's plan is near its optimum.

    (1) ``evaluate`` equals a hand rollout with q_k = quantity(x_k, u_k, d_k), k = 0..Np-1.
    (2) NMPC's optimum is no worse than MPC-DF's plan applied to the plant (exact, same OCP).
    (3) The first inputs: with the plan suboptimal by dJ for NMPC's cost and H = d2J/dU2 at
    NMPC's optimum, a quadratic cost gives |du_0| <= sqrt(2 dJ [H^-1]_00) (Cauchy-Schwarz in the
    H-norm); the test allows 1.5 times that plus 1e-6 |u| for the solvers. The existing agreement
    test's bound (c * the plan's variation / gain) does not apply: with these weights MPC-DF's plan
    is nearly flat (|dv| < 1) while holding u instead of v moves v by ~1e5 over one 5 ms step.
    """
    import casadi as ca

    from flatmpc.controllers.mpc_df import make_mpc_df

    system, maps, sc = qc
    sc = dataclasses.replace(sc, v_bounds=(-np.inf, np.inf),
                             cost=dataclasses.replace(sc.cost, quantities=BRYSON_QUANTITIES))
    mpc = make_mpc_df(system, maps, sc)
    nmpc = make_nmpc_ipopt(system, maps, sc, v_bounds=(-np.inf, np.inf), warm_start=False)
    Um = ca.MX.sym("U", system.nu, sc.Np)
    x_sym = ca.MX.sym("x", system.nx)
    D_sym = ca.MX.sym("D", nmpc.n_dbar_orders * system.nd, sc.Np + 1)
    Jm = nmpc.rollout(x_sym, Um, D_sym)[2]
    hess = ca.Function("rollout_hessian", [x_sym, Um, D_sym], [ca.hessian(Jm, ca.vec(Um))[0]])
    F = make_rk4(system, sc.Ts, nmpc.options.substeps)
    names = list(BRYSON_QUANTITIES)
    idx = [system.quantity_names.index(n) for n in names]
    w = np.array([BRYSON_QUANTITIES[n] for n in names])
    rng = np.random.default_rng(SEED + 7)
    dbar = np.zeros(nmpc.n_dbar_orders * system.nd)
    preview = np.zeros((nmpc.n_preview, dbar.size))
    zero_d = np.zeros((system.nd, 2 * nmpc.options.substeps + 1))
    for x in _random_states(system, 5, rng, frac=0.1):
        mpc.reset()
        nmpc.reset()
        u_mpc = mpc.step(0.0, x, dbar, np.zeros((0, 3))).copy()
        u_nmpc = nmpc.step(0.0, x, dbar, preview).copy()
        assert nmpc.last_status is StepStatus.OK, nmpc.last_return_status
        U = nmpc.plan()["U"]
        # (1) the cost by hand: x' Q x on x_1..x_Np, v' R v and q' W q on the nodes 0..Np-1
        J, xk = 0.0, x.copy()
        for k in range(sc.Np):
            vk = np.asarray(maps.flat_input(xk, U[:, k], dbar, system.p_default)).ravel()
            qk = np.asarray(system.quantities_function(xk, U[:, k], dbar[: system.nd], system.p_default)).ravel()[idx]
            xk = np.asarray(F(xk, U[:, k], zero_d, system.p_default)).ravel()
            J += float(vk @ nmpc.R @ vk + xk @ nmpc.Q @ xk + qk @ (w * qk))
        J += float(xk @ nmpc.P @ xk)
        D = nmpc.dbar_nodes(dbar, preview)
        assert nmpc.evaluate(x, dbar, preview, U) == pytest.approx(J, rel=1e-9)
        assert nmpc.last_cost == pytest.approx(J, rel=1e-7)
        # (2) and (3)
        U_mpc = _mpc_df_plan_on_plant(system, maps, mpc, x, sc.Ts, nmpc.options.substeps)
        dJ = nmpc.evaluate(x, dbar, preview, U_mpc) - nmpc.last_cost
        assert dJ >= -1e-9 * abs(nmpc.last_cost), dJ
        Hinv = np.linalg.inv(np.asarray(hess(x, U, D), dtype=float))
        tol = 1.5 * np.sqrt(2.0 * max(dJ, 0.0) * Hinv[0, 0]) + 1e-6 * abs(float(u_mpc[0]))
        err = float(np.max(np.abs(u_nmpc - u_mpc)))
        assert err <= tol, f"x={x}: |u_nmpc - u_mpcdf| = {err:.4g} N > derived tolerance {tol:.4g} N"


def test_sqp_converged_reaches_ipopt(qc):
    """sqpmethod + qrqp iterated to convergence gives IPOPT's plan to 1e-6 (random x and roads).

    The v bound is tightened to +-8 (optimal |v| here is 1..30) so that some instances have it active.
    """
    system, maps, sc = qc
    vb = {"v_bounds": (-8.0, 8.0)}
    ip = make_nmpc_ipopt(system, maps, sc, warm_start=False, **vb)
    sq = make_nmpc_sqp(system, maps, sc, max_sqp_iter=100, warm_start=False, **vb)
    rng = np.random.default_rng(SEED + 1)
    n_active = 0
    for x in _random_states(system, 6, rng, frac=0.2):
        dbar, preview = _smooth_road(rng, sc.Ts, sc.Np)
        u_ip = ip.step(0.0, x, dbar, preview).copy()
        u_sq = sq.step(0.0, x, dbar, preview).copy()
        assert ip.last_status is StepStatus.OK and sq.last_status is StepStatus.OK, (
            ip.last_return_status, sq.last_return_status)
        P_ip, P_sq = ip.plan(), sq.plan()
        u_scale = max(1.0, float(np.max(np.abs(P_ip["U"]))))
        assert np.max(np.abs(P_sq["U"] - P_ip["U"])) <= 1e-6 * u_scale
        assert abs(u_sq[0] - u_ip[0]) <= 1e-6 * u_scale
        assert abs(sq.last_cost - ip.last_cost) <= 1e-6 * max(1.0, abs(ip.last_cost))
        n_active += int(np.any(np.abs(P_ip["V"]) >= 8.0 * (1 - 1e-6)))
    assert 1 <= n_active < 6, f"{n_active} of 6 instances with an active v bound; want both kinds"


def test_rti_tracks_ipopt_in_closed_loop(qc):
    """One SQP iteration per step from the shifted solution stays close to IPOPT over 40 steps."""
    system, maps, sc = qc
    F = make_rk4(system, sc.Ts, 4)
    ip, rti = make_nmpc_ipopt(system, maps, sc), make_nmpc_sqp(system, maps, sc)
    assert rti.options.max_sqp_iter == 1
    x_ip = x_rti = np.array([0.002, 0.02, 0.0, 0.0])
    zero = np.zeros((1, 9))
    d, pv = np.zeros(ip.n_dbar_orders), np.zeros((ip.n_preview, ip.n_dbar_orders))
    worst = 0.0
    for k in range(40):
        u1, u2 = ip.step(k * sc.Ts, x_ip, d, pv).copy(), rti.step(k * sc.Ts, x_rti, d, pv).copy()
        # the cold first step converges (cold_sqp_iter), then one iteration per step
        assert rti.last_status is StepStatus.OK and (k == 0 or rti.last_iterations == 1)
        assert np.all(np.isfinite(u2))
        worst = max(worst, float(np.max(np.abs(u1 - u2))))
        x_ip = np.asarray(F(x_ip, u1, zero, system.p_default)).ravel()
        x_rti = np.asarray(F(x_rti, u2, zero, system.p_default)).ravel()
    assert worst < 1.0  # newtons, against inputs of ~100 N
    assert np.max(np.abs(x_ip - x_rti)) < 1e-4


def test_fallback_uses_shifted_plan_and_stays_finite(qc):
    """A solve that fails the checks applies the previous plan one step on (FALLBACK + event)."""
    system, maps, sc = qc
    c = make_nmpc_ipopt(system, maps, sc, max_iter=1, cold_max_iter=1, warm_start=False, feasibility_tol=1e-15)
    d, pv = np.zeros(c.n_dbar_orders), np.zeros((c.n_preview, c.n_dbar_orders))
    c.step(0.0, np.zeros(4), d, pv)  # x = 0, d = 0: the zero guess is optimal
    assert c.last_status in (StepStatus.OK, StepStatus.INACCURATE)
    plan = c.plan()["U"].copy()
    u = c.step(sc.Ts, np.array([0.01, 0.1, 0.0, 0.0]), d, pv).copy()
    assert c.last_status is StepStatus.FALLBACK
    np.testing.assert_array_equal(u, plan[:, 1])
    assert [e.kind for e in c.events] == ["solver_failed", "fallback"]
    assert np.isnan(c.last_cost) and np.all(np.isfinite(c.last_v))

    first = make_nmpc_sqp(system, maps, sc, rti_feasibility_tol=1e-15, cold_sqp_iter=1)  # no converging solve
    x0 = np.array([0.01, 0.1, 0.0, 0.0])
    u0 = first.step(0.0, x0, d, pv)
    assert first.last_status is StepStatus.FALLBACK
    safe = np.asarray(maps.input_map(x0, np.zeros(1), d[: maps.n_dbar], system.p_default)).ravel()
    np.testing.assert_allclose(u0, safe, rtol=1e-12)  # the safe input: input map at v = 0
    assert "no plan yet" in first.events[-1].message


def test_preview_enters_prediction(qc):
    """The previewed road changes the solution; without preview the controller asks for none."""
    system, maps, sc = qc
    c = make_nmpc_ipopt(system, maps, sc)
    nop = make_nmpc_ipopt(system, maps, sc, preview=False)
    assert (c.n_preview, nop.n_preview) == (sc.Np, 0) and c.n_dbar_orders == 3
    x = np.zeros(4)
    d0 = np.zeros(3)
    c.step(0.0, x, d0, np.zeros((5, 3)))
    U_flat = c.plan()["U"]
    c.reset()
    t = (np.arange(1, 6) * sc.Ts)[:, None]
    bump = np.hstack([0.5 * t**2, t, np.ones_like(t)])  # zr = t^2/2 ahead [m]
    c.step(0.0, x, d0, bump)
    # u_k = input_map(x_k, v_k, dbar_k) with |v_k| small: the road acceleration ahead moves the
    # planned force by about mu * zr'' plus the tire force of the predicted wheel motion
    assert np.min(np.abs(c.plan()["U"][0, 1:] - U_flat[0, 1:])) > 1.0
    # without preview: the Taylor extrapolation of dbar, exact for this quadratic road
    d_now = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(nop.dbar_nodes(d_now, np.zeros((0, 3))), c.dbar_nodes(d_now, bump), atol=1e-15)


def test_options_validation(qc):
    system, maps, sc = qc
    Q, R = np.eye(4), 1.0
    with pytest.raises(UnknownOptionError, match="ipopt, sqp"):
        NMPCOptions(Q=Q, R=R, solver="fatrop")
    with pytest.raises(UnknownOptionError, match="qrqp, osqp, proxqp"):
        NMPCOptions(Q=Q, R=R, solver="sqp", qpsol="qpoases")
    with pytest.raises(UnknownOptionError, match="v, u"):
        NMPCOptions(Q=Q, R=R, bound_on="x")
    with pytest.raises(ConfigurationError, match="positive integer"):
        NMPCOptions(Q=Q, R=R, Np=0)
    with pytest.raises(ConfigurationError, match="ignores it"):
        NMPCOptions(Q=Q, R=R, u_bounds=(-1.0, 1.0))
    with pytest.raises(ConfigurationError, match="only applies to solver='sqp'"):
        NMPCOptions(Q=Q, R=R, qpsol="osqp")
    with pytest.raises(DimensionError, match=r"\(4,\) or \(4, 4\)"):
        NMPCController(system, maps, NMPCOptions(Q=np.eye(3), R=R))
    with pytest.raises(UnknownOptionError, match="max_sqp_iter"):
        make_nmpc_sqp(system, maps, sc, max_sqp_iters=3)
    with pytest.raises(UnknownOptionError, match="chassis_acceleration"):
        NMPCController(system, maps, NMPCOptions(Q=Q, R=R, quantity_weights={"comfort": 1.0}))
    with pytest.raises(ConfigurationError, match="finite and >= 0"):
        NMPCOptions(Q=Q, R=R, quantity_weights={"chassis_acceleration": -1.0})
    with pytest.raises(dataclasses.FrozenInstanceError):
        o = NMPCOptions(Q=Q, R=R)
        o.Np = 3  # type: ignore[misc]


def test_bounds_on_u_are_respected(qc):
    """bound_on='u': |u| <= u_max at the solution, also when the unbounded optimum is larger."""
    system, maps, sc = qc
    c = make_nmpc_ipopt(system, maps, sc, bound_on="u", u_bounds=(-50.0, 50.0))
    assert c.decision == "v"  # u bounds become nonlinear constraints on input_map
    u = c.step(0.0, np.array([0.02, 0.2, 0.0, 0.0]), np.zeros(3), np.zeros((5, 3)))
    assert c.last_status is StepStatus.OK
    assert np.max(np.abs(c.plan()["U"])) <= 50.0 * (1 + 1e-6)
    assert abs(u[0]) == pytest.approx(50.0, rel=1e-6)


@pytest.mark.slow
def test_closed_loop_paper_road_cost_matches_mpc_df(record_property):
    """Paper road, 14 s: NMPC-IPOPT and MPC-DF closed-loop costs J within a factor 1.02.

    Both minimise the same stage cost; MPC-DF holds v and predicts on the chain, NMPC holds u on
    the nonlinear model, so over the run they differ only by that discretization (measured:
    8.4238e5 vs 8.4243e5, ratio 1.00007, on the 2-core dev machine; NMPC-IPOPT ~10 s).
    """
    from flatmpc.compare import compare

    res = compare("quarter_car", ["mpc-df", "nmpc-ipopt"], road="paper", scenario="default")  # the paper's
    J_df, J_nmpc = res.run("mpc-df").cost, res.run("nmpc-ipopt").cost
    record_property("J_mpc_df", J_df)
    record_property("J_nmpc_ipopt", J_nmpc)
    print(f"closed-loop J: MPC-DF {J_df:.6g}, NMPC-IPOPT {J_nmpc:.6g}, ratio {J_nmpc / J_df:.6f}")
    assert not any(r.diverged for r in res.runs)
    assert res.run("nmpc-ipopt").status_counts["FALLBACK"] == 0
    assert 1 / 1.02 <= J_nmpc / J_df <= 1.02


def test_a_cold_ipopt_solve_continues_past_max_iter(qc):
    """A cold start that stops at max_iter continues from its last iterate up to cold_max_iter in the step:
    with 1 iteration per solve the first step still converges (and counts every iteration), without the
    cold budget (cold_max_iter = max_iter) it falls back."""
    system, maps, sc = qc
    x = _random_states(system, 1, np.random.default_rng(SEED), 0.3)[0]
    d0, prev = _smooth_road(np.random.default_rng(SEED + 1), sc.Ts, 5)
    cold = make_nmpc_ipopt(system, maps, sc, max_iter=1, cold_max_iter=1000)
    u = cold.step(0.0, x, d0, prev).copy()
    assert cold.last_status is StepStatus.OK and cold.last_iterations > 1
    ref = make_nmpc_ipopt(system, maps, sc)  # the same optimum with the whole budget in one solve
    np.testing.assert_allclose(u, ref.step(0.0, x, d0, prev), rtol=1e-6, atol=1e-6 * np.max(np.abs(u)))
    short = make_nmpc_ipopt(system, maps, sc, max_iter=1, cold_max_iter=1)
    short.step(0.0, x, d0, prev)
    assert short.last_status is StepStatus.FALLBACK and short.last_iterations == 1
    assert "1 iterations per solve (1000 on cold starts)" in cold.describe()


def test_auto_decision_is_u_where_the_gain_is_not_finite_at_a_limit() -> None:
    """A heater through a valve whose heat is Pmax sqrt(u), started closed: the decoupling is not finite at u = 0
    (the lower limit), so the v-parametrized NLP is undefined there; 'auto' optimizes u (IPOPT had stopped at
    'Invalid_Number_Detected' on every step)."""
    import casadi as ca

    from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
    from flatmpc.controllers.nmpc.factories import _starts_singular
    from flatmpc.flatness import derive_flatness

    T, u = ca.SX.sym("T"), ca.SX.sym("u")
    P, C, k = ca.SX.sym("P"), ca.SX.sym("C"), ca.SX.sym("k")
    s = FlatSystem(name="valve_heater", states=[Signal(T, "K", "temperature", (280.0, 400.0))],
                   inputs=[Signal(u, "1", "valve", (0.0, 1.0), limits=(0.0, 1.0))],
                   parameters=[Parameter(P, 5000.0, "W"), Parameter(C, 1000.0, "J/K"), Parameter(k, 20.0, "W/K")],
                   dynamics=[(P * ca.sqrt(u) - k * (T - 293.15)) / C], flat_output=[T])
    maps = derive_flatness(s)
    sc = Scenario(cost=CostWeights(Q={"T": 1.0}, R=1e-6), Ts=0.5, Np=10, duration=5.0, x0={"T": 293.15},
                  limits={"u": (0.0, 1.0)})
    assert _starts_singular(s, maps, sc)
    wide = Scenario(cost=CostWeights(Q={"T": 1.0}, R=1e-6), Ts=0.5, Np=10, duration=5.0, x0={"T": 293.15},
                    limits={"u": (0.04, 1.0)})
    assert not _starts_singular(s, maps, wide)  # finite gain at every candidate input


def test_the_fallback_warning_quotes_the_first_cause() -> None:
    """A command-line user never sees the events: the warning names the first fallback's cause."""
    from flatmpc.controllers.base import ControllerEvent
    from flatmpc.controllers.registry import fallback_warning

    events = [ControllerEvent(k, 0.1 * k, kind, msg) for k in range(3, 10) for kind, msg in (
        ("solver_failed", f"ipopt returned 'Invalid_Number_Detected' (step {k})"),
        ("fallback", "using the plan of 1 step(s) ago"))]
    text = fallback_warning("nmpc-ipopt", events, 20)
    assert text is not None and "The first, at step 3: ipopt returned 'Invalid_Number_Detected' (step 3)." in text
    assert fallback_warning("nmpc-ipopt", events[:2], 20) is None  # 1 of 20: under the share
