"""MPC-DF's one-call step for nonlinear state maps against the numpy path it replaces.

Own systems, not bundled: ``whirl`` (flat output y = th + 0.3 th^3, a nonlinear state map; operating
point away from x = 0 through a setpoint) and a two-state system with a disturbance in the flat
output (``preview`` model). The compiled call (``_nl_call``) must give the closed loop of the numpy
path (``_nl_call = None``) to rounding, on the unconstrained shortcut and on steps where the v box
binds and the QP runs.
"""

from __future__ import annotations

import casadi as ca
import controller_systems as cs
import numpy as np
import pytest

from flatmpc import FlatSystem, Parameter, Signal
from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions
from flatmpc.flatness import derive_flatness
from flatmpc.references import Setpoint
from flatmpc.roads import resolve_road
from flatmpc.simulation import simulate


def _whirl() -> FlatSystem:
    cs.KIND = "whirl"
    return cs.build()


def _pair(system, maps, **opts):
    """The same controller twice, both with the Python step (the C step is tested in
    test_mpc_df_c_engine.py): compiled terms, and forced onto the numpy path."""
    opts = {"engine": "python", **opts}
    a = MPCDFController(system, maps, MPCDFOptions(**opts))
    b = MPCDFController(system, maps, MPCDFOptions(**opts))
    b._nl_call = None
    return a, b


@pytest.mark.parametrize("v_box", [np.inf, 3.0])
def test_compiled_nonlinear_step_equals_the_numpy_path(v_box):
    system = _whirl()
    maps = derive_flatness(system)
    assert maps.state_map_kind == "nonlinear"
    a, b = _pair(system, maps, Ts=0.01, Np=8, Q={"th": 10.0, "w": 0.1}, R=1e-3, v_min=-v_box, v_max=v_box,
                 reference=Setpoint({"y": 0.6}))
    assert a._nl_call is not None
    ra = simulate(system, a, None, 1.0, 0.01, x0={"th": 0.0})
    rb = simulate(system, b, None, 1.0, 0.01, x0={"th": 0.0})
    scale = np.max(np.abs(rb.u))
    np.testing.assert_allclose(ra.u, rb.u, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(ra.x, rb.x, rtol=0, atol=1e-9)
    assert ra.x[-1, 0] + 0.3 * ra.x[-1, 0] ** 3 == pytest.approx(0.6, abs=0.06)  # it moves to the setpoint (from y = 0)
    if np.isfinite(v_box):
        assert a.n_qp > 0 and a.n_unconstrained > 0  # both branches ran: the box binds early on
    else:
        assert a.n_qp == 0
    assert a.n_fallbacks == b.n_fallbacks == 0


def test_compiled_nonlinear_step_with_a_previewed_disturbance():
    x1, x2, u, d = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u"), ca.SX.sym("d")
    k = ca.SX.sym("k")
    system = FlatSystem(
        name="dist_pair",
        states=[Signal(x1, "m", range=(-1, 1)), Signal(x2, "m/s", range=(-3, 3))],
        inputs=[Signal(u, "N", range=(-20, 20))],
        disturbances=[Signal(d, "m", range=(-0.2, 0.2))],
        parameters=[Parameter(k, 2.0, "1/s^2")],
        dynamics=[x2 + 0.5 * d, -k * ca.sin(x1) + (1.5 + 0.5 * ca.cos(x1)) * u + k * d],
        flat_output=[x1 + 0.2 * x1**3],
        output_names=["y"],
    )
    maps = derive_flatness(system)
    assert maps.state_map_kind == "nonlinear"
    a, b = _pair(system, maps, Ts=0.01, Np=6, Q={"x1": 20.0, "x2": 0.2}, R=1e-3, disturbance_model="preview")
    assert a._nl_call is not None and a.n_preview == 6 and np.any(a.Dr != 0)  # d enters the flat coordinates
    road = resolve_road("bump", 1)
    ra = simulate(system, a, road, 0.8, 0.01, x0={"x1": 0.1})
    rb = simulate(system, b, road, 0.8, 0.01, x0={"x1": 0.1})
    np.testing.assert_allclose(ra.u, rb.u, rtol=0, atol=1e-9 * np.max(np.abs(rb.u)))


def test_large_horizons_and_rows_keep_the_numpy_path():
    system = _whirl()
    maps = derive_flatness(system)
    big = MPCDFController(system, maps, MPCDFOptions(Ts=0.01, Np=40, Q={"th": 1.0}, R=1e-3))
    assert big._nl_call is None  # NU^2 Np nx above the expanded-code cap: BLAS path
    limited = MPCDFController(system, maps, MPCDFOptions(Ts=0.01, Np=8, Q={"th": 1.0}, R=1e-3,
                                                         u_min=-2.5, u_max=2.5))
    assert limited._nl_call is None  # input-limit rows: the per-stage prediction of the numpy path


@pytest.mark.parametrize(("Q", "R"), [({"x1": 1e4, "x2": 1e-4}, 1e-10), ({"x1": 1e6, "x2": 1e-3}, 1e-12)])
def test_the_compiled_step_solves_an_ill_conditioned_qp_as_accurately_as_numpy(Q, R, monkeypatch):
    """cond(Hs) ~ 6e5 on a nonlinear state map of our own (tests/hold_systems.bent_drift): the compiled step's
    unconstrained plan (symbolic Cholesky, nonlinear_compiled.spd_solve) equals the numpy path's to 1e-10
    relative; CasADi's symbolic solve it replaced was off by 1.7e-8 and 4.3e-7 (checked here too)."""
    import casadi as ca
    from hold_systems import bent_drift

    import flatmpc.controllers.mpc_df.nonlinear_compiled as nc
    from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions

    system = bent_drift()
    maps = derive_flatness(system)
    base = dict(Ts=0.02, Np=10, Q=Q, R=R, disturbance_model="preview", engine="python", solver="boxqp")
    x, d, pv = np.array([0.8, -0.3]), np.zeros(1), np.zeros((10, 1))

    def rel_error() -> float:
        a = MPCDFController(system, maps, MPCDFOptions(**base))  # the compiled step
        b = MPCDFController(system, maps, MPCDFOptions(**base, hessian_update_tol=1e-300))  # numpy path
        assert a._nl_call is not None and b._nl_call is None
        a.step(0.0, x, d, pv)
        b.step(0.0, x, d, pv)
        assert np.linalg.cond(a.Hs) > 1e5
        return float(np.max(np.abs(a.ws.plan - b.ws.plan)) / np.max(np.abs(b.ws.plan)))

    assert rel_error() < 1e-10
    monkeypatch.setattr(nc, "spd_solve", lambda H, g: ca.solve(H, g))
    assert rel_error() > 1e-9  # the test tells the two solves apart
