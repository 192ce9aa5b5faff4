"""MPC-DF with weights on named quantities, the DARE terminal cost and the hot path.

Quarter car: chassis/wheel acceleration, tire and suspension deflection and chassis
displacement are affine in the flat coordinates (z, v, dbar) (x = from_flat(z, dbar),
u = input_map(x, v, dbar)); the actuator force is not.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions, flat_quantity_matrices, make_mpc_df
from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.flatness import derive_flatness
from flatmpc.qp import kkt_residuals
from flatmpc.scenario import CostWeights
from flatmpc.system import FlatSystem, Parameter

LINEAR_Q = ("chassis_displacement", "suspension_deflection", "chassis_acceleration", "tire_deflection",
            "wheel_acceleration")
BRYSON = {"chassis_acceleration": 1.0, "tire_deflection": 1.0 / 0.001**2, "suspension_deflection": 1.0 / 0.1**2}
X_TEST = np.array([0.02, 0.3, 0.01, -0.5])
D_TEST = np.array([0.05, 0.4, 2.0])
SEED = 7


@pytest.fixture(scope="module")
def qc(loaded_model, derived_maps):
    m = loaded_model("quarter_car")
    return m.system, derived_maps("quarter_car"), m.scenario


def _true_quantities(system, maps, names, z, v, dbar):
    """q(x, u, d) at x = from_flat(z, dbar), u = input_map(x, v, dbar), d = dbar[:nd]."""
    p = system.p_default
    x = np.asarray(maps.from_flat(z, dbar, p), dtype=float).ravel()
    u = np.asarray(maps.input_map(x, v, dbar, p), dtype=float).ravel()
    q = np.asarray(system.quantities_function(x, u, dbar[: system.nd], p), dtype=float).ravel()
    idx = [system.quantity_names.index(n) for n in names]
    return q[idx], x, u


def _random_point(system, maps, rng):
    lo = np.array([s.range[0] for s in system.states])
    hi = np.array([s.range[1] for s in system.states])
    x = rng.uniform(lo, hi)
    dbar = rng.uniform(-1, 1, maps.n_dbar) * np.array([0.1, 1.0, 10.0])
    z = np.asarray(maps.to_flat(x, dbar, system.p_default), dtype=float).ravel()
    return z, rng.uniform(-3000, 3000, system.nu), dbar


def test_quantities_are_affine_in_flat_coordinates(qc) -> None:
    """The extracted (Cz, Cv, Cd, q0) reproduce the true quantities and their finite differences."""
    system, maps, _ = qc
    Cz, Cv, Cd, q0 = flat_quantity_matrices(system, maps, LINEAR_Q, v_scale=np.array([3000.0]))
    rng = np.random.default_rng(SEED)
    for _ in range(10):
        z, v, dbar = _random_point(system, maps, rng)
        q, _, _ = _true_quantities(system, maps, LINEAR_Q, z, v, dbar)
        lin = q0 + Cz @ z + Cv @ v + Cd @ dbar
        scale = np.abs(Cz) @ np.abs(z) + np.abs(Cv) @ np.abs(v) + np.abs(Cd) @ np.abs(dbar)
        assert np.all(np.abs(lin - q) <= 1e-9 * scale + 1e-15), (lin, q)
        # central differences of the true quantity in each coordinate
        w = np.concatenate([z, v, dbar])
        J = np.hstack([Cz, Cv, Cd])
        for j in range(w.size):
            h = 1e-4 * max(1.0, abs(w[j]))
            wp, wm = w.copy(), w.copy()
            wp[j] += h
            wm[j] -= h
            sp = np.split(wp, [4, 5])
            sm = np.split(wm, [4, 5])
            fd = (_true_quantities(system, maps, LINEAR_Q, *sp)[0] - _true_quantities(system, maps, LINEAR_Q, *sm)[0])
            fd /= 2 * h
            assert np.allclose(fd, J[:, j], rtol=1e-5, atol=1e-7 * np.max(np.abs(J), axis=1).max()), (j, fd, J[:, j])
    # the paper's relations: zs'' = (L'' + (mu/kt) v - mu zr'')/ms, zu'' = zr'' - v/kt, zu - zr = -L''/kt
    ms, mu, kt = 216.75, 28.85, 184000.0
    i_acc, i_wheel, i_tire = (LINEAR_Q.index(n) for n in ("chassis_acceleration", "wheel_acceleration",
                                                           "tire_deflection"))
    assert np.allclose(Cz[i_acc], [0, 0, 1 / ms, 0]) and np.isclose(Cv[i_acc, 0], mu / (kt * ms))
    assert np.isclose(Cd[i_acc, 2], -mu / ms) and np.isclose(Cv[i_wheel, 0], -1 / kt)
    assert np.isclose(Cd[i_wheel, 2], 1.0)
    assert np.allclose(Cz[i_tire], [0, 0, -1 / kt, 0], rtol=1e-12)


def test_nonlinear_and_unknown_quantities_are_rejected(qc) -> None:
    system, maps, sc = qc
    with pytest.raises(ConfigurationError, match="actuator_force"):
        flat_quantity_matrices(system, maps, ["actuator_force"], v_scale=np.array([3000.0]))
    with pytest.raises(ConfigurationError, match="actuator_power"):
        make_mpc_df(system, maps, sc, quantities={"actuator_power": 1.0})
    with pytest.raises(UnknownOptionError, match="chassis_acceleration"):
        make_mpc_df(system, maps, sc, quantities={"comfort": 1.0})
    with pytest.raises(ConfigurationError, match="finite and >= 0"):
        MPCDFOptions(Ts=0.01, Np=5, Q={}, R=1.0, quantities={"chassis_acceleration": -1.0})
    with pytest.raises(ConfigurationError, match="finite and >= 0"):
        CostWeights(Q={}, R=1.0, quantities={"chassis_acceleration": float("nan")})
    with pytest.raises(UnknownOptionError, match="tire_deflection"):
        CostWeights(Q={}, R=1.0, quantities={"tyre": 1.0}).quantity_vector(system.quantity_names)
    w = CostWeights(Q={}, R=1.0, quantities=BRYSON).quantity_vector(system.quantity_names)
    assert w[system.quantity_names.index("tire_deflection")] == pytest.approx(1e6) and np.sum(w > 0) == 3


def test_quantity_weights_need_a_linear_state_map(loaded_model, derived_maps) -> None:
    m = loaded_model("flexible_joint")
    with pytest.raises(ConfigurationError, match="linear state map"):
        make_mpc_df(m.system, derived_maps("flexible_joint"), m.scenario, quantities={"link_angle": 1.0})


def _horizon_cost(c, system, maps, W, V, x, dbar, preview):
    """sum_{i=1..Np} x_i'Q x_i + v_i'R v_i + sum_{k=0..Np-1} q_k'W q_k by rollout through the true maps."""
    names = tuple(W)
    w = np.array([W[n] for n in names])
    z = np.asarray(maps.to_flat(x, dbar, system.p_default), dtype=float).ravel()
    d_nodes = [dbar, *preview]
    S, Dr = maps.state_map_matrices()
    J = 0.0
    for k in range(c.Np):
        q, _, _ = _true_quantities(system, maps, names, z, V[k : k + 1], d_nodes[k])
        J += float(q @ (w * q)) + float(V[k] * c.R[0, 0] * V[k])
        z = c.Ad @ z + c.Bd[:, 0] * V[k]
        xi = S @ z + Dr @ d_nodes[k + 1]  # "preview": the previewed road at t_{k+1}
        J += float(xi @ c.Qbar[k * 4 : (k + 1) * 4, k * 4 : (k + 1) * 4] @ xi)
    return J


def test_condensed_qp_is_the_stage_cost_and_unconstrained_optimum(qc) -> None:
    """J(V) - J(0) = V'HV + 2 g'V for the rollout cost; the plan is -H^-1 g (the fast path, exact)."""
    system, maps, sc = qc
    free = dataclasses.replace(sc, v_bounds=(-np.inf, np.inf))
    preview = np.tile(D_TEST, (sc.Np, 1)) * np.linspace(1.0, 1.3, sc.Np)[:, None]
    plans = {}
    for fast in (True, False):
        c = make_mpc_df(system, maps, free, disturbance_model="preview", quantities=BRYSON, solver="daqp",
                        unconstrained_fast_path=fast)
        c.step(0.0, X_TEST, D_TEST, preview)
        assert c.last_status == StepStatus.OK and (c.n_unconstrained, c.n_qp) == ((1, 0) if fast else (0, 1))
        plans[fast] = c.ws.plan.copy()
    P = c.qp_problem(scaled=False)
    z = c.M @ X_TEST + c.N @ D_TEST
    g = c.F @ z + c.G @ preview.reshape(-1) + c.Gd @ D_TEST + c.g0
    assert np.allclose(P.g, g, rtol=1e-12, atol=0)
    rng = np.random.default_rng(SEED)
    J0 = _horizon_cost(c, system, maps, BRYSON, np.zeros(sc.Np), X_TEST, D_TEST, preview)
    for _ in range(3):
        V = rng.normal(size=sc.Np) * 2000.0
        J = _horizon_cost(c, system, maps, BRYSON, V, X_TEST, D_TEST, preview)
        model = V @ c.H @ V + 2 * g @ V
        assert J - J0 == pytest.approx(model, rel=1e-8), (J - J0, model)
    Vstar = np.linalg.solve(c.H, -g)
    for fast, plan in plans.items():
        assert np.max(np.abs(plan - Vstar)) <= 1e-8 * np.max(np.abs(Vstar)), fast
    assert kkt_residuals(c.qp_problem(scaled=True), c.last_qp).ok(1e-8)


def test_quantity_weights_active_bounds_kkt(qc) -> None:
    """A point whose optimum leaves the box: backends agree and satisfy the KKT conditions."""
    system, maps, sc = qc
    x = np.array([0.08, 1.5, -0.05, -1.5])
    plans = {}
    for solver in ("daqp", "proxsuite", "quadprog"):
        c = make_mpc_df(system, maps, sc, solver=solver, quantities=BRYSON, eps_abs=1e-10, terminal_cost="dare",
                        disturbance_model="preview")
        c.step(0.0, x, D_TEST, np.tile(D_TEST, (sc.Np, 1)))
        assert c.last_status == StepStatus.OK and c.n_qp == 1, solver
        assert kkt_residuals(c.qp_problem(scaled=True), c.last_qp).ok(1e-6), solver
        plans[solver] = c.ws.plan.copy()
    ref = plans["daqp"]
    assert np.sum(np.abs(ref) >= 3000 - 1e-6) >= 1, "the point must activate a bound"
    for solver, V in plans.items():
        assert np.max(np.abs(V - ref)) <= 1e-6 * np.max(np.abs(ref)), solver


def _double_integrator() -> FlatSystem:
    q, w, f, m = ca.SX.sym("q"), ca.SX.sym("w"), ca.SX.sym("f"), ca.SX.sym("m")
    from flatmpc.system import Quantity

    return FlatSystem(
        name="di", states=[q, w], inputs=[f], parameters=[Parameter(m, 2.0, "kg")], dynamics=[w, f / m],
        flat_output=[q], quantities=[Quantity("accel", f / m, "m/s^2"), Quantity("pos_minus_one", q - 1.0, "m")],
    )


@pytest.mark.parametrize("quantities", [{}, {"accel": 2.0}])
def test_dare_terminal_makes_mpc_the_lqr_for_any_horizon(quantities) -> None:
    """Unconstrained, terminal_cost='dare': v(k) = -K z for Np = 1, 3, 10 (K of the stage cost with cross terms)."""
    system = _double_integrator()
    maps = derive_flatness(system)
    Ts, Q, R = 0.1, {"q": 3.0, "w": 0.5}, 0.2
    x = np.array([0.7, -0.4])
    c = None
    firsts = []
    for Np in (1, 3, 10):
        c = MPCDFController(system, maps, MPCDFOptions(Ts=Ts, Np=Np, Q=Q, R=R, terminal_cost="dare",
                                                       quantities=quantities))
        c.step(0.0, x, np.zeros(0), np.zeros((0, 0)))
        firsts.append(float(c.last_v[0]))
    # LQR in z = x (S = I here) with q = accel = v: Qz = Q, Rz = R + w, N = 0 ... computed generally:
    Qz = np.diag([3.0, 0.5]) + c.Cz.T @ c.Wq @ c.Cz
    Rz = np.array([[R]]) + c.Cv.T @ c.Wq @ c.Cv
    Nz = c.Cz.T @ c.Wq @ c.Cv
    P = solve_discrete_are(c.Ad, c.Bd, Qz, Rz, s=Nz)
    K = np.linalg.solve(Rz + c.Bd.T @ P @ c.Bd, c.Bd.T @ P @ c.Ad + Nz.T)
    assert np.allclose(firsts, float(-(K @ x)[0]), rtol=1e-8), (firsts, -(K @ x))
    if quantities:
        assert np.isclose(c.Cv[0, 0], 1.0) and np.allclose(c.Cz, 0.0)  # accel = f/m = v for y = q


def test_quantity_offset_enters_the_linear_term() -> None:
    """q = position - 1 has q0 = -1: the plan regulates the position towards 1 (no dbar, "paper")."""
    system = _double_integrator()
    maps = derive_flatness(system)
    c = MPCDFController(system, maps, MPCDFOptions(Ts=0.1, Np=10, Q={}, R=1e-4, quantities={"pos_minus_one": 1.0}))
    assert np.allclose(c.q0, [-1.0]) and np.any(c.g0 != 0)
    x = np.zeros(2)
    for k in range(300):  # simulate the chain exactly (S = I, u = m v): position -> 1
        c.step(k * 0.1, x, np.zeros(0), np.zeros((0, 0)))
        v = float(c.last_v[0])
        x = c.Ad @ x + c.Bd[:, 0] * v
    assert abs(x[0] - 1.0) < 1e-3 and abs(x[1]) < 1e-3


def test_hot_path_modes_and_paths_agree(qc) -> None:
    """compiled vs buffer evaluation and fast path vs backend give the same u along a short run."""
    system, maps, sc = qc
    rng = np.random.default_rng(SEED)
    size = np.geomspace(1e-3, 1.0, 30)
    xs = rng.uniform(-1, 1, (30, 4)) * np.array([0.08, 1.5, 0.05, 1.5]) * size[:, None]
    ctrls = {
        (mode, fast): make_mpc_df(system, maps, sc, disturbance_model="preview", quantities=BRYSON, solver="daqp",
                                  fast_mode=mode, unconstrained_fast_path=fast, profile=True, terminal_cost="dare")
        for mode in ("compiled", "buffer") for fast in (True, False)
    }
    U = {k: [] for k in ctrls}
    for x, a in zip(xs, size, strict=True):
        d = a * D_TEST
        pv = np.tile(d, (sc.Np, 1))
        for k, c in ctrls.items():
            U[k].append(float(c.step(0.0, x, d, pv)[0]))
    ref = np.array(U["compiled", False])
    for k, u in U.items():
        assert np.allclose(u, ref, rtol=1e-7, atol=1e-6), k
    c = ctrls["compiled", True]
    assert c.n_unconstrained + c.n_qp == 30 and c.n_unconstrained > 0 and c.n_qp > 0, (c.n_unconstrained, c.n_qp)
    assert ctrls["compiled", False].n_qp == 30 and np.all(c.timing >= 0) and c.timing.sum() > 0
    assert "hot path" in c.describe() and "quantity weights" in c.describe()


def test_factory_passes_the_scenario_quantity_weights(qc):
    """make_mpc_df builds its options from the scenario's CostWeights, quantities included
    (a regression: they were once dropped, silently)."""
    system, maps, sc = qc
    cost = dataclasses.replace(sc.cost, quantities=BRYSON)
    c = make_mpc_df(system, maps, dataclasses.replace(sc, cost=cost))
    assert dict(c.options.quantities) == BRYSON
    assert make_mpc_df(system, maps, sc).options.quantities == {}
