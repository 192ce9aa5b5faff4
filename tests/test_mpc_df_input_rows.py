"""MPC-DF's actuator-limit rows on every stage against an independent oracle.

The rows linearize ``u_i = input_map(x_i, v_i, dbar_i)`` along a plan V, i = 0..Np-1, with x_i
the v-held prediction. For a linear state map that prediction is exact, so the oracle needs no
controller internals: ``z_0 = to_flat(x)``, ``z_{i+1} = Ad z_i + Bd v_i`` (the maps' exact ZOH
chain), ``x_i = from_flat(z_i)``, ``u_i = input_map(x_i, v_i)``. The rows must be its Jacobian
(central differences) and reproduce U at the linearization point.

The system is our own: two inputs coupled through a state-dependent decoupling matrix and cubic
drag, four states, so that the stage blocks of the mapped Jacobians (nu x nx and nu x nu) are
neither scalars nor square in the same way; a reshape that mixes stages and states fails here
(it did: the future-stage rows were wrong for nx > 1 and nu > 1 until this test).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flatmpc import FlatSystem, Parameter, Signal
from flatmpc.flatness import derive_flatness

NP = 6
TS = 0.02


def _coupled_skid() -> FlatSystem:
    px, vx, py, vy = (ca.SX.sym(n) for n in ("px", "vx", "py", "vy"))
    fx, fy = ca.SX.sym("fx"), ca.SX.sym("fy")
    m, c3 = ca.SX.sym("m"), ca.SX.sym("c3")
    ax = (fx + 0.3 * fy - c3 * vx**3) / m
    ay = (fy - 0.2 * ca.tanh(px) * fx - c3 * vy**3) / m - 2.0
    return FlatSystem(
        name="coupled_skid",
        states=[Signal(px, "m", range=(-1.5, 1.5)), Signal(vx, "m/s", range=(-2, 2)),
                Signal(py, "m", range=(-1.5, 1.5)), Signal(vy, "m/s", range=(-2, 2))],
        inputs=[Signal(fx, "N", range=(-10, 10), limits=(-3.0, 3.0)),
                Signal(fy, "N", range=(-5, 15), limits=(0.0, 6.0))],
        parameters=[Parameter(m, 0.9, "kg"), Parameter(c3, 0.5, "N s^3/m^3")],
        dynamics=[vx, ax, vy, ay],
        flat_output=[px, py],
        output_names=["X", "Y"],
    )


@pytest.fixture(scope="module")
def setup():
    from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions

    system = _coupled_skid()
    maps = derive_flatness(system)
    assert maps.state_map_kind == "linear"
    opts = MPCDFOptions(Ts=TS, Np=NP, Q={"px": 50.0, "py": 50.0, "vx": 1.0, "vy": 1.0}, R=1e-2,
                        u_min=(-3.0, 0.0), u_max=(3.0, 6.0), input_limit_stages=NP, max_iter=200)
    ctrl = MPCDFController(system, maps, opts)
    return system, maps, ctrl


def _oracle(system, maps, x: np.ndarray, V: np.ndarray) -> np.ndarray:
    """U (Np, nu) along the exact v-held prediction of the plan V (module docstring)."""
    p = system.p_default
    Ad, Bd = (np.asarray(a, dtype=float) for a in maps.brunovsky_discrete(TS))
    nu = system.nu
    z = np.asarray(maps.to_flat(x, np.zeros(maps.n_dbar), p), dtype=float).reshape(-1)
    xi = x.copy()
    out = []
    for i in range(NP):
        v = V[i * nu : (i + 1) * nu]
        out.append(np.asarray(maps.input_map(xi, v, np.zeros(maps.n_dbar), p), dtype=float).reshape(-1))
        z = Ad @ z + Bd @ v
        xi = np.asarray(maps.from_flat(z, np.zeros(maps.n_dbar), p), dtype=float).reshape(-1)
    return np.array(out)


def _rows(ctrl, system, maps, x: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows (Np*nu, NU) in V's units, base (Np*nu,)) with u_lin(V') = base + rows V' (from the QP rows)."""
    z = np.asarray(maps.to_flat(x, np.zeros(maps.n_dbar), system.p_default), dtype=float).reshape(-1)
    out = ctrl._force_rows(ctrl.S, ctrl.Dr, x, np.zeros(ctrl.n_dbar), z, V)
    r0 = ctrl.n_state_rows
    A, lo, hi = out["A"][r0:], out["l"][r0:], out["u"][r0:]
    umin, umax = np.tile(ctrl.u_min, NP), np.tile(ctrl.u_max, NP)
    scale = (umax - umin) / (hi - lo)  # rows were divided by a positive scale
    rows = A * scale[:, None] / ctrl.Dv[None, :]
    base = umin - lo * scale
    return rows, base


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_input_rows_are_the_jacobian_of_the_inputs_along_the_plan(setup, seed: int) -> None:
    system, maps, ctrl = setup
    rng = np.random.default_rng(seed)
    x = rng.uniform([-0.8, -1.0, -0.8, -1.0], [0.8, 1.0, 0.8, 1.0])
    V = rng.normal(size=ctrl.NU) * 3.0
    rows, base = _rows(ctrl, system, maps, x, V)
    U = _oracle(system, maps, x, V).reshape(-1)
    np.testing.assert_allclose(base + rows @ V, U, rtol=1e-9, atol=1e-9)
    J = np.zeros_like(rows)
    for j in range(ctrl.NU):
        h = 1e-5 * (1.0 + abs(V[j]))
        e = np.zeros(ctrl.NU)
        e[j] = h
        J[:, j] = (_oracle(system, maps, x, V + e).reshape(-1) - _oracle(system, maps, x, V - e).reshape(-1)) / (2 * h)
    err = np.max(np.abs(rows - J)) / max(1.0, np.max(np.abs(J)))
    assert err < 1e-6, f"input rows differ from the central-difference Jacobian by {err:.3g} (relative)"
    # causality: u_i does not depend on v_j for j > i
    for i in range(NP):
        assert np.all(rows[i * 2 : (i + 1) * 2, (i + 1) * 2 :] == 0.0)


def test_planned_inputs_respect_the_limits_on_every_stage(setup) -> None:
    """A step whose unconstrained plan leaves the limits: the solved plan's inputs (oracle) stay inside."""
    system, maps, ctrl = setup
    ctrl.reset()
    x = np.array([0.9, 0.8, -0.7, 0.5])  # far from the origin: the regulator wants more than 3 N / 6 N
    u = ctrl.step(0.0, x, np.zeros(ctrl.n_dbar), np.zeros((0, 0)))
    assert ctrl.last_status.name == "OK", [e.message for e in ctrl.events]
    U = _oracle(system, maps, x, ctrl.ws.plan.copy())
    span = ctrl.u_max - ctrl.u_min
    assert np.all(U >= ctrl.u_min - 1e-4 * span) and np.all(U <= ctrl.u_max + 1e-4 * span), U
    assert np.any(np.isclose(U, ctrl.u_min, atol=1e-3 * span) | np.isclose(U, ctrl.u_max, atol=1e-3 * span)), \
        f"the limits should bind on this step: {U}"
    np.testing.assert_allclose(u, U[0], atol=1e-6 * span.max())


def test_affine_input_maps_skip_the_relinearization():
    """u affine in (x, v): the rows are exact along any plan, so each step solves once; else it re-solves."""
    from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions
    from flatmpc.simulation import simulate

    p, w, f = ca.SX.sym("p"), ca.SX.sym("w"), ca.SX.sym("f")
    lin = FlatSystem(name="damped_mass", states=[Signal(p, "m", range=(-2, 2)), Signal(w, "m/s", range=(-3, 3))],
                     inputs=[Signal(f, "N", range=(-5, 5))], parameters=[Parameter(ca.SX.sym("c"), 0.4, "N s/m")],
                     dynamics=[w, f - 0.4 * w - 2.0 * p], flat_output=[p], output_names=["y"])
    opts = {"Ts": 0.02, "Np": 10, "Q": {"p": 50.0, "w": 1.0}, "R": 1e-3, "u_min": -1.0, "u_max": 1.0}
    ctrl = MPCDFController(lin, derive_flatness(lin), MPCDFOptions(**opts))
    assert ctrl.rows.layout.exact
    res = simulate(lin, ctrl, None, 0.6, 0.02, x0={"p": 0.8})
    assert np.min(res.u) == pytest.approx(-1.0)  # the limit binds
    assert ctrl.n_qp == res.n_steps  # one solve per step
    assert not _nonaffine_controller().rows.layout.exact  # tanh(px) fx and cubic drag


def _nonaffine_controller():
    from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions

    system = _coupled_skid()
    opts = MPCDFOptions(Ts=TS, Np=NP, Q={"px": 1.0}, R=1e-2, u_min=(-3.0, 0.0), u_max=(3.0, 6.0))
    return MPCDFController(system, derive_flatness(system), opts)
