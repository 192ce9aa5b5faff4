"""MPC-DF formulation: condensing, hand-derived gains, the paper's matrices, scaling, fallback."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions, StateConstraint, make_mpc_df
from flatmpc.controllers.mpc_df_condensed import condensed_prediction
from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.flatness import derive_flatness
from flatmpc.qp import kkt_residuals
from flatmpc.system import FlatSystem, Parameter

MS, MU, KT = 216.75, 28.85, 184000.0
X_TEST = np.array([0.02, 0.3, 0.01, -0.5])  # zs [m], vs [m/s], zu [m], vu [m/s]
D_TEST = np.array([0.05, 0.4, 0.0])  # zr [m], zr' [m/s], zr'' [m/s^2]
NO_PREVIEW = np.zeros((0, 3))


@pytest.fixture(scope="module")
def qc(loaded_model, derived_maps):
    m = loaded_model("quarter_car")
    return m.system, derived_maps("quarter_car"), m.scenario


def test_paper_state_map_and_prediction(qc) -> None:
    """S, Dr of the derived maps are the paper's eq. 12; Phi, Psi propagate the chain exactly."""
    system, maps, sc = qc
    S_paper = np.array(
        [[1 / MS, 0, MU / (KT * MS), 0], [0, 1 / MS, 0, MU / (KT * MS)], [0, 0, -1 / KT, 0], [0, 0, 0, -1 / KT]]
    )
    Dr_paper = np.array([[-MU / MS, 0], [0, -MU / MS], [1, 0], [0, 1]])
    S, Dr = maps.state_map_matrices()
    assert np.allclose(S, S_paper, rtol=1e-12, atol=0)
    assert np.allclose(Dr[:, :2], Dr_paper, rtol=1e-12) and np.all(Dr[:, 2] == 0)
    Ad, Bd = maps.brunovsky_discrete(sc.Ts)
    Phi, Psi = condensed_prediction(Ad, Bd, 4)
    rng = np.random.default_rng(0)
    z, V = rng.normal(size=4), rng.normal(size=4)
    zk, Z = z.copy(), []
    for k in range(4):
        zk = Ad @ zk + Bd[:, 0] * V[k]
        Z.append(zk)
    assert np.allclose(Phi @ z + Psi @ V, np.concatenate(Z), rtol=1e-12, atol=1e-15)
    # The controller's condensed matrices from the paper's hand-written S (eqs. 13-14).
    c = make_mpc_df(system, maps, sc)
    Phi5, Psi5 = condensed_prediction(Ad, Bd, 5)
    sig = np.kron(np.eye(5), S_paper)
    Qb = np.kron(np.eye(5), sc.cost.Q_matrix(system.state_names))
    H = Psi5.T @ sig.T @ Qb @ sig @ Psi5 + sc.cost.R * np.eye(5)
    F = Psi5.T @ sig.T @ Qb @ sig @ Phi5
    assert np.allclose(c.H, H, rtol=1e-10, atol=0) and np.allclose(c.F, F, rtol=1e-10, atol=0)
    # the flat coordinates without a CasADi call: z = M x + N dbar equals to_flat (paper eq. 5-6)
    z_paper = [MS * X_TEST[0] + MU * X_TEST[2], MS * X_TEST[1] + MU * X_TEST[3],
               KT * (D_TEST[0] - X_TEST[2]), KT * (D_TEST[1] - X_TEST[3])]
    assert np.allclose(c.M @ X_TEST + c.N @ D_TEST + c.z_offset, z_paper, rtol=1e-12)


@pytest.mark.parametrize("model", ["paper", "preview"])
def test_unconstrained_solution_is_minus_Hinv_g(qc, model: str) -> None:
    system, maps, sc = qc
    c = make_mpc_df(system, maps, sc, disturbance_model=model)
    preview = np.tile(D_TEST, (sc.Np, 1)) * np.linspace(1.0, 1.2, sc.Np)[:, None] if model == "preview" else NO_PREVIEW
    u = c.step(0.0, X_TEST, D_TEST, preview)
    P = c.qp_problem(scaled=False)
    Vstar = np.linalg.solve(P.H, -P.g)
    assert np.all(np.abs(Vstar) < 3000.0), "the test point must leave the bounds inactive"
    assert np.max(np.abs(c.ws.plan - Vstar)) <= 1e-8 * np.max(np.abs(Vstar))
    # the unscaled linear term is F z (+ G dbar_pred)
    z = c.M @ X_TEST + c.N @ D_TEST
    g = c.F @ z + (c.G @ preview.reshape(-1) if model == "preview" else 0.0)
    assert np.allclose(P.g, g, rtol=1e-12, atol=1e-30)
    # paper eq. 15 for the input
    zr2 = D_TEST[2]
    dz, dv = X_TEST[0] - X_TEST[2], X_TEST[1] - X_TEST[3]
    F_susp = 21700 * dz + 2170 * dz**3 + 1200 * dv + 120 * dv**2 * np.sign(dv)
    u_paper = MU / KT * c.last_v[0] - MU * zr2 - KT * X_TEST[2] + F_susp + KT * D_TEST[0]
    assert np.isclose(u[0], u_paper, rtol=1e-10)


def _double_integrator() -> FlatSystem:
    q, w, f, m = ca.SX.sym("q"), ca.SX.sym("w"), ca.SX.sym("f"), ca.SX.sym("m")
    return FlatSystem(
        name="di", states=[q, w], inputs=[f], parameters=[Parameter(m, 2.0, "kg")], dynamics=[w, f / m],
        flat_output=[q],
    )


def test_np1_pure_chain_hand_derived_gain() -> None:
    """Np = 1, y = q, z = (q, q'): v = -(Bd'Q Ad z)/(Bd'Q Bd + r) with Bd = (Ts^2/2, Ts)."""
    system = _double_integrator()
    maps = derive_flatness(system)
    Ts, q1, q2, r = 0.1, 3.0, 0.5, 0.2
    c = MPCDFController(system, maps, MPCDFOptions(Ts=Ts, Np=1, Q={"q": q1, "w": q2}, R=r))
    x = np.array([0.7, -0.4])
    c.step(0.0, x, np.zeros(0), np.zeros((0, 0)))
    z1, z2 = x  # S = I for this chain
    num = q1 * Ts**2 / 2 * (z1 + Ts * z2) + q2 * Ts * z2
    den = q1 * Ts**4 / 4 + q2 * Ts**2 + r
    assert np.isclose(c.last_v[0], -num / den, rtol=1e-10)
    assert np.isclose(c._u_out[0], 2.0 * c.last_v[0], rtol=1e-10)  # u = m v


def test_unscaled_qp_fails_kkt_scaled_passes(qc) -> None:
    """SI units: diag(H) ~ 1e-7 and Q changes H by ~1e-6 relative; unscaled solves miss the optimum."""
    system, maps, sc = qc
    rel = {}
    for scaling in (True, False):
        for solver in ("proxsuite", "daqp"):
            c = make_mpc_df(system, maps, sc, solver=solver, scaling=scaling)
            c.step(0.0, X_TEST, D_TEST, NO_PREVIEW)
            assert c.last_status == StepStatus.OK  # the solver reports success either way
            P = c.qp_problem(scaled=False)
            k = kkt_residuals(P, (c.ws.plan, np.zeros(0), np.zeros(P.n)))
            rel[scaling, solver] = k.stationarity_rel
    assert c.condition_numbers()["H_minus_R_max"] < 1e-12
    for solver in ("proxsuite", "daqp"):
        assert rel[True, solver] < 1e-9, rel
        assert rel[False, solver] > 1e-8, rel  # a 1e-8 error is 1 % of Q's whole effect on H


def test_active_bounds_kkt_and_backends_agree(qc) -> None:
    from flatmpc.qp import installed_qpsolvers

    system, maps, sc = qc
    x = np.array([0.08, 1.5, -0.05, -1.5])
    plans = {}
    for solver in ("proxsuite", "daqp", *installed_qpsolvers()):
        c = make_mpc_df(system, maps, sc, solver=solver, eps_abs=1e-10, terminal_cost="dare")
        c.step(0.0, x, D_TEST, NO_PREVIEW)
        assert c.last_status == StepStatus.OK, solver
        assert kkt_residuals(c.qp_problem(scaled=True), c.last_qp).ok(1e-6), solver
        plans[solver] = c.ws.plan.copy()
    ref = plans["daqp"]
    assert np.sum(np.abs(ref) >= 3000 - 1e-6) >= 1, "the point must activate a bound"
    for solver, V in plans.items():
        assert np.max(np.abs(V - ref)) <= 1e-6 * np.max(np.abs(ref)), solver


def test_infeasible_qp_recovers_all_soft(qc) -> None:
    """An infeasible hard state constraint: the all-soft QP of the same data, INACCURATE, an event
    naming the relaxed rows, a finite u, and a plan that moves toward the constraint."""
    system, maps, sc = qc
    cons = (StateConstraint({"zs": 1.0, "zu": -1.0}, 0.5, 0.6, "suspension_travel"),)
    c = make_mpc_df(system, maps, sc, state_constraints=cons)
    u = c.step(0.0, X_TEST, D_TEST, NO_PREVIEW)
    assert c.last_status == StepStatus.INACCURATE and np.all(np.isfinite(u))
    ev = c.events[-1]
    assert ev.kind == "soft_recovery" and ev.step == 0 and "suspension_travel[1]" in ev.message, ev.message
    assert c.n_recoveries == 1 and c.n_fallbacks == 0
    # every stage at the v bound that raises the travel fastest
    assert np.allclose(c.last_v, 3000.0, rtol=1e-12, atol=0.0)


def test_state_constraint_rows_match_prediction(qc) -> None:
    """The rows l <= A V <= u are exactly lo <= a' x_i <= hi along the predicted states."""
    system, maps, sc = qc
    a = {"zs": 1.0, "zu": -1.0}
    c = make_mpc_df(system, maps, sc, disturbance_model="preview",
                    state_constraints=(StateConstraint(a, -0.08, 0.08, "travel"),))
    preview = np.tile(D_TEST, (5, 1))
    c.step(0.0, X_TEST, D_TEST, preview)
    assert c.last_status == StepStatus.OK
    P = c.qp_problem(scaled=False)
    S, Dr = maps.state_map_matrices()
    z = c.M @ X_TEST + c.N @ D_TEST
    V = np.random.default_rng(1).normal(size=5) * 1000
    Z = (c.Phi @ z + c.Psi @ V).reshape(5, 4)
    travel = np.array([(S @ Zi + Dr @ di)[0] - (S @ Zi + Dr @ di)[2] for Zi, di in zip(Z, preview, strict=False)])
    AV = P.A @ V
    # A V - l = (a'x_i - lo) * row_scale: compare via the affine offset
    assert np.allclose((AV - P.l) / (AV - P.u), (travel + 0.08) / (travel - 0.08), rtol=1e-9)


def test_actuator_limits_linearization(qc) -> None:
    """At V = previous plan the linearized u-rows reproduce input_map along the prediction."""
    system, maps, sc = qc
    c = make_mpc_df(system, maps, sc, u_min=-2500.0, u_max=2500.0)
    x = np.array([0.02, 0.3, 0.05, 0.35])  # zu = zr: the tire force term is 0, |u| ~ 700 N
    c.step(0.0, x, D_TEST, NO_PREVIEW)
    c.step(0.005, x * 0.99, D_TEST, NO_PREVIEW)
    assert c.last_status == StepStatus.OK
    u0 = c._u_out[0]
    assert -2500.0 - 1e-6 <= u0 <= 2500.0 + 1e-6
    # the first row is u(k) itself: exact for the affine-in-v input map
    P = c.qp_problem(scaled=False)
    row0 = P.A[0] @ c.ws.plan
    lo, hi = P.l[0], P.u[0]
    # the row is normalized: u(k) = -2500 + (row0 - lo) * (5000 / (hi - lo))
    assert np.isclose(-2500.0 + (row0 - lo) * 5000.0 / (hi - lo), u0, rtol=1e-8)


def test_options_validation() -> None:
    with pytest.raises(UnknownOptionError, match="preview"):
        MPCDFOptions(Ts=0.01, Np=5, Q={}, R=1.0, disturbance_model="future")  # type: ignore[arg-type]
    with pytest.raises(UnknownOptionError, match="proxsuite"):
        MPCDFOptions(Ts=0.01, Np=5, Q={}, R=1.0, solver="nosuch")
    with pytest.raises(ConfigurationError):
        MPCDFOptions(Ts=-1.0, Np=5, Q={}, R=1.0)
    with pytest.raises(ConfigurationError):
        MPCDFOptions(Ts=0.01, Np=5, Q={}, R=1.0, v_min=1.0, v_max=-1.0)
    with pytest.raises(ConfigurationError):
        MPCDFOptions(Ts=0.01, Np=5, Q={}, R=1.0, solver="daqp", box_as_rows=True)
    with pytest.raises(ConfigurationError):
        MPCDFOptions(Ts=0.01, Np=5, Q={}, R=1.0, u_min=-1.0)
    with pytest.raises(UnknownOptionError, match="dare"):
        MPCDFOptions(Ts=0.01, Np=5, Q={}, R=1.0, terminal_cost="lqr")  # type: ignore[arg-type]


def test_factory_rejects_unknown_override_and_state(qc) -> None:
    system, maps, sc = qc
    with pytest.raises(UnknownOptionError, match="solver"):
        make_mpc_df(system, maps, sc, solvr="daqp")
    with pytest.raises(UnknownOptionError, match="zs"):
        make_mpc_df(system, maps, sc, Q={"zz": 1.0})
    c = make_mpc_df(system, maps, sc, solver="daqp")
    assert c.n_preview == 0 and c.n_dbar_orders == 3 and "daqp" in c.describe()


@pytest.mark.parametrize("solver", ["proxsuite", "daqp"])
def test_reset_reproduces_a_fresh_controller_bit_for_bit(loaded_model, derived_maps, solver) -> None:
    """reset() forgets the backend's warm start too: a reset controller and a freshly built one
    give identical plans (QP solved every step; the two-link arm, where the bounds are active)."""
    m = loaded_model("two_link_arm")
    maps = derived_maps("two_link_arm")
    kw = {"solver": solver, "unconstrained_fast_path": False}
    rng = np.random.default_rng(3)
    xs = rng.uniform(-1.0, 1.0, size=(12, m.system.nx))
    empty = np.zeros(0)
    preview = np.zeros((0, 0))

    def plans(ctrl):
        return np.array([ctrl.step(0.01 * k, x, empty, preview).copy() for k, x in enumerate(xs)])

    used = make_mpc_df(m.system, maps, m.scenario, **kw)
    first = plans(used)
    used.reset()
    again = plans(used)
    fresh = plans(make_mpc_df(m.system, maps, m.scenario, **kw))
    assert used.n_qp == len(xs)  # the QP path was taken, so the backend's state mattered
    if solver == "daqp":
        np.testing.assert_array_equal(first, fresh)
        np.testing.assert_array_equal(again, fresh)
    else:
        # Two fresh ProxSuite workspaces already differ at ~1e-11 relative (the arrays' memory
        # alignment changes Eigen's vectorised sums), so "the same" means within the solver's
        # accuracy here: eps_abs = 1e-9 on the scaled QP.
        np.testing.assert_allclose(first, fresh, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(again, fresh, rtol=1e-9, atol=1e-9)
