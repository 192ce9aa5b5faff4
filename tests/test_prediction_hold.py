"""MPC-DF's prediction under the input the plant holds (:mod:`flatmpc.controllers.mpc_df.hold`).

Systems of our own (tests/hold_systems.py), none bundled: a linear spring cart with a disturbance
force (the u-held chain must be the plant's exact zero-order hold), a base-excited mass with a
quadratic damper, binding actuator and position limits and a bump (the within-sample feedback moves
with the velocity), and a nonlinear state map with a disturbance (the drift on every step path).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hold_systems import bent_drift, spring_cart

import flatmpc
from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions
from flatmpc.controllers.mpc_df.condensing import condensed_prediction, toeplitz_blocks
from flatmpc.controllers.mpc_df.hold import discretize_feedback, drift_prediction, feedback_at, hold_discretization
from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.export import compiler_or_reason
from flatmpc.flatness import derive_flatness
from flatmpc.roads.base import Disturbance
from flatmpc.roads.bump import Bump
from flatmpc.simulation import SimulationOptions, simulate

MODEL = Path(__file__).resolve().parent / "hold_systems.py"
TS = 0.005


@pytest.fixture(scope="module")
def cart():
    system = spring_cart()
    return system, derive_flatness(system)


def _plant_step(system, x, u, w_coeffs, Ts, n=4000):
    """The plant's step with u held and w(tau) = c0 + c1 tau + c2 tau^2 (tau = s / Ts): RK4 with n
    substeps (error ~1e-15), as one CasADi mapaccum call."""
    nx = system.nx
    xs, t, c = ca.SX.sym("x", nx), ca.SX.sym("t"), ca.SX.sym("c", 3)
    us = ca.SX.sym("u", system.nu)
    h = Ts / n

    def f(xx, tau):
        return system.f(xx, us, c[0] + c[1] * tau + c[2] * tau**2, system.p_default)

    k1 = f(xs, t)
    k2 = f(xs + h / 2 * k1, t + 0.5 / n)
    k3 = f(xs + h / 2 * k2, t + 0.5 / n)
    k4 = f(xs + h * k3, t + 1.0 / n)
    rk4 = ca.Function("rk4", [xs, t, us, c], [xs + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    steps = rk4.mapaccum("rk4_n", n, [0], [0])
    X = steps(np.asarray(x, dtype=float), np.arange(n)[None, :] / n, np.asarray(u, dtype=float), np.asarray(w_coeffs))
    return np.asarray(X, dtype=float)[:, -1]


def test_u_hold_is_the_exact_zero_order_hold_of_a_linear_plant(cart):
    """spring_cart (linear) with w quadratic in time: the u-held one-sample model is exact, the v-held one
    is not (the test can tell them apart)."""
    system, maps = cart
    p = system.p_default
    S, Dr = maps.state_map_matrices(p)
    Ts = 4 * TS
    hu = hold_discretization(maps, Ts, "u", np.zeros(2), np.zeros(maps.n_dbar), p, S, Dr)
    hv = hold_discretization(maps, Ts, "v", np.zeros(2), np.zeros(maps.n_dbar), p, S, Dr)
    rng = np.random.default_rng(3)
    worst_u = worst_v = 0.0
    for _ in range(8):
        x, u = rng.uniform(-0.5, 0.5, 2) * [0.1, 1.0], rng.uniform(-50, 50, 1)
        w0, a1, a2 = rng.uniform(-20, 20, 3)
        exact_x = _plant_step(system, x, u, (w0, a1, a2), Ts)
        exact = np.asarray(maps.to_flat(exact_x, [w0 + a1 + a2], p)).ravel()
        z = np.asarray(maps.to_flat(x, [w0], p)).ravel()
        v = np.asarray(maps.flat_input(x, u, [w0], p)).ravel()
        scale = np.abs(exact) + np.abs(z)
        pu = hu.Ad @ z + hu.Bd @ v + hu.E[0] @ [a1] + hu.E[1] @ [a2]
        pv = hv.Ad @ z + hv.Bd @ v
        worst_u = max(worst_u, float(np.max(np.abs(pu - exact) / scale)))
        worst_v = max(worst_v, float(np.max(np.abs(pv - exact) / scale)))
    assert worst_u < 1e-11, worst_u
    assert worst_v > 1e-3, worst_v
    assert hv.has_drift is False and hu.has_drift is True


def test_drift_prediction_stacks_each_samples_change():
    """Pd against the recursion z(k+i+1) = Ad z(k+i) + E[0] a1_i + E[1] a2_i, with a1_i, a2_i the
    coefficients of the quadratic through three samples (np.polyfit; the last stage centred)."""
    rng = np.random.default_rng(5)
    nz, nb = 3, 2
    for Np in (1, 2, 6):
        Ad, E = rng.standard_normal((nz, nz)) * 0.5, rng.standard_normal((2, nz, nb))
        Pd = drift_prediction(Ad, E, Np)
        D = rng.standard_normal((Np + 1, nb))
        z, want = np.zeros(nz), []
        for i in range(Np):
            idx = [0, 1] if Np == 1 else ([i, i + 1, i + 2] if i <= Np - 2 else [i - 1, i, i + 1])
            tau = np.array(idx, dtype=float) - i
            coef = np.polyfit(tau, D[idx], len(idx) - 1)  # highest power first, one column per entry
            a1 = coef[-2]
            a2 = coef[-3] if len(idx) == 3 else np.zeros(nb)
            z = Ad @ z + E[0] @ a1 + E[1] @ a2
            want.append(z)
        np.testing.assert_allclose(Pd @ D.reshape(-1), np.concatenate(want), rtol=1e-12, atol=1e-12)
    Ad = rng.standard_normal((nz, nz)) * 0.5
    # the Toeplitz helper of condensed_prediction: Psi's blocks Ad^(i-j) Bd
    Np, Bd = 6, rng.standard_normal((nz, 1))
    _, Psi = condensed_prediction(Ad, Bd, Np)
    blocks = np.stack([np.linalg.matrix_power(Ad, j) @ Bd for j in range(Np)])
    np.testing.assert_allclose(Psi, toeplitz_blocks(blocks), rtol=1e-14, atol=1e-14)
    assert np.all(Psi[:nz, 1:] == 0.0)  # lower block-triangular


def _base_experiment(**changes):
    exp = flatmpc.Experiment.from_model(str(MODEL))
    if changes:
        model = dataclasses.replace(exp.model, scenario=dataclasses.replace(exp.scenario, **changes))
        exp = flatmpc.Experiment.from_model(model)
    return exp


def _one_step_errors(exp, result, hold, local=False):
    """|z(k+1) - prediction| of a one-sample model along a run, per flat coordinate: K at the flat origin,
    or (``local``) at each sample's state and input, as ``hold_update_tol`` re-discretizes."""
    maps, p = exp.maps, exp.system.p_default
    S, Dr = maps.state_map_matrices(p)
    nb = maps.n_dbar
    N = result.u.shape[0]
    dbar = result.d.reshape(N + 1, -1)[:, :nb]
    z = np.array([np.asarray(maps.to_flat(result.x[k], dbar[k], p)).ravel() for k in range(N + 1)])
    h = hold_discretization(maps, TS, hold, np.zeros(exp.system.nx), np.zeros(nb), p, S, Dr)
    err = []
    for k in range(N - 1):
        if local:
            K, Kd = feedback_at(maps, result.x[k], result.u[k], dbar[k], p, S, Dr)
            h = discretize_feedback(maps, TS, K, Kd)
        P1 = drift_prediction(h.Ad, h.E, 2)[: h.Ad.shape[0]]  # stage 0's drift: the quadratic through k, k+1, k+2
        v = np.asarray(maps.flat_input(result.x[k], result.u[k], dbar[k], p)).ravel()
        err.append(z[k + 1] - (h.Ad @ z[k] + h.Bd @ v + P1 @ dbar[k : k + 3].reshape(-1)))
    return np.abs(np.array(err))


def test_u_held_prediction_follows_the_zoh_plant_far_closer_than_the_v_held_one():
    """Under the zero-order hold the u-held one-sample model is second order in the within-sample
    increments, the v-held one first order: along the same closed loop its error is far smaller."""
    exp = _base_experiment()
    run = exp.run("mpc-df")
    ev = _one_step_errors(exp, run, "v")[:, 1]
    eu = _one_step_errors(exp, run, "u")[:, 1]  # K at the origin: the damper's |x'| term is missing
    el = _one_step_errors(exp, run, "u", local=True)[:, 1]
    assert np.median(eu) < 0.01 * np.median(ev), (np.median(eu), np.median(ev))
    # measured: 4000x (median), 110x (90 %), 40x (largest: where x' changes sign inside the sample)
    for q, ratio in ((50, 0.01), (90, 0.02), (100, 0.05)):
        assert np.percentile(el, q) < ratio * np.percentile(ev, q), (q, np.percentile(el, q), np.percentile(ev, q))


@pytest.mark.slow
def test_u_held_prediction_tracks_nmpc_where_the_v_held_one_does_not():
    """Limits bind (F at 200 N, x inside 2 cm of a 6 cm base bump): the u-held MPC-DF's closed-loop cost
    is within 2 % of NMPC-IPOPT's (same problem, exact model), the v-held one's more than 20 % above."""
    from flatmpc.compare import compare

    exp = _base_experiment(limits={"F": (-200.0, 200.0), "x": (-0.02, 0.02)})
    res = compare(exp.model, ["mpc-df", "nmpc-ipopt"])
    cost = {r.name: r.cost for r in res.runs}
    assert all(r.violations["F"][0] == 0 for r in res.runs)
    assert abs(cost["mpc-df"] - cost["nmpc-ipopt"]) <= 0.02 * cost["nmpc-ipopt"], cost
    rv = compare(exp.model, ["mpc-df"], overrides={"mpc-df": {"prediction_hold": "v"}}).runs[0]
    assert rv.cost > 1.2 * cost["nmpc-ipopt"], (rv.cost, cost)


@pytest.mark.slow
def test_u_held_prediction_exceeds_a_soft_limit_less_than_the_v_held_one():
    """A limit that cannot be held everywhere (7 cm bump, 160 N, 2.2 cm): fewer and smaller excesses."""
    from flatmpc.compare import compare

    exp = _base_experiment(road=Bump(height=0.07, length=1.0, speed=8.0, start=0.1),
                           limits={"F": (-160.0, 160.0), "x": (-0.022, 0.022)})
    ru = compare(exp.model, ["mpc-df"]).runs[0]
    rv = compare(exp.model, ["mpc-df"], overrides={"mpc-df": {"prediction_hold": "v"}}).runs[0]
    (nu_, eu), (nv, ev) = ru.violations["x"][:2], rv.violations["x"][:2]
    assert ru.violations["F"][0] == rv.violations["F"][0] == 0
    assert nu_ < nv and eu < 0.5 * ev, (ru.violations["x"], rv.violations["x"])


def test_the_hold_is_re_discretized_where_the_damping_moved_and_reset_restores_it():
    exp = _base_experiment()
    c = exp.make_controller("mpc-df")
    assert c.options.prediction_hold == "u" and c.options.hold_update_tol == pytest.approx(0.05)  # zoh + limits
    H0, F0 = c.H.copy(), c.F.copy()
    first = exp.run(c)
    assert c.n_hold_updates > 0  # the quadratic damper's feedback moves with the velocity
    assert "re-discretized along the plan" in c.describe()
    # the backend solved with the re-condensed Hessian, not the constructed one
    np.testing.assert_allclose(c.qp.current_problem().H[: c.NU, : c.NU], c.Hs, rtol=1e-14, atol=0)
    assert not np.array_equal(c.Hs, c.hess._constructed["Hs"])
    c.reset()
    assert c.n_hold_updates == 0 and np.array_equal(c.H, H0) and np.array_equal(c.F, F0)
    again = exp.run(c)
    fresh = exp.run(exp.make_controller("mpc-df"))
    tol = 1e-14 * max(1.0, float(np.max(np.abs(fresh.u))))
    np.testing.assert_allclose(again.u, fresh.u, rtol=0, atol=tol)
    np.testing.assert_allclose(first.u, fresh.u, rtol=0, atol=tol)


def test_a_linear_plant_is_never_re_discretized(cart):
    """dv/dx is constant (decided symbolically): nothing to update, whatever the tolerance."""
    system, maps = cart
    opts = MPCDFOptions(Ts=TS, Np=8, Q={"y": 1e4}, R=1e-6, prediction_hold="u", hold_update_tol=0.0)
    c = MPCDFController(system, maps, opts)
    assert c.pred.hold_jac is None and c.n_hold_updates == 0


class _Wave(Disturbance):
    """w(t) = 3 sin(7 t) + 2 sin(23 t) [N] and its derivatives."""

    name = "wave"
    nd = 1
    max_order = 3

    def evaluate(self, t: np.ndarray, order: int = 2) -> np.ndarray:
        t = np.asarray(t, dtype=float).reshape(-1)
        out = np.empty((t.size, order + 1, 1))
        for k in range(order + 1):
            out[:, k, 0] = (3.0 * 7.0**k * np.sin(7.0 * t + k * np.pi / 2)
                            + 2.0 * 23.0**k * np.sin(23.0 * t + k * np.pi / 2))
        return out


@pytest.mark.slow
@pytest.mark.compiled
@pytest.mark.skipif(compiler_or_reason()[0] is None, reason=compiler_or_reason()[1] or "no compiler")
def test_the_drift_on_a_nonlinear_state_map_is_the_same_on_every_step_path():
    """bent_drift (z2 = x2 + 0.5 x1^2) with a previewed disturbance force, u held: the numpy path, the
    compiled nonlinear step and the C step give one closed loop; the drift moves it (u != v held)."""
    system = bent_drift()
    maps = derive_flatness(system)
    base = dict(Ts=0.02, Np=10, Q={"x1": 40.0, "x2": 1.0}, R=1e-3, v_min=-5.0, v_max=5.0,
                disturbance_model="preview", prediction_hold="u")
    runs = {}
    for key, kw in {"numpy": {"engine": "python", "hessian_update_tol": 1e-12},
                    "compiled": {"engine": "python", "solver": "boxqp"},
                    "c": {"engine": "c", "solver": "boxqp"},
                    "v_held": {"engine": "python", "solver": "boxqp", "prediction_hold": "v"}}.items():
        ctrl = MPCDFController(system, maps, MPCDFOptions(**{**base, **kw}))
        assert ctrl.terms.Pd is not None or key == "v_held"
        if key == "compiled":
            assert ctrl._nl_call is not None
        if key == "c":
            assert ctrl.engine == "c", ctrl.engine_reason
        runs[key] = simulate(system, ctrl, _Wave(), 1.0, 0.02, x0=np.array([0.8, -0.3]),
                             options=SimulationOptions(maps=maps))
    ref = runs["compiled"].u
    scale = max(1.0, float(np.max(np.abs(ref))))
    for key in ("numpy", "c"):
        assert np.max(np.abs(runs[key].u - ref)) <= 1e-8 * scale, key
    assert np.max(np.abs(runs["v_held"].u - ref)) > 1e-3 * scale  # the drift term is not a no-op


def test_a_controller_that_predicts_the_other_hold_is_flagged():
    exp = _base_experiment()
    c = exp.make_controller("mpc-df", prediction_hold="u", hold_update_tol=None)
    r = simulate(exp.system, c, exp.disturbance, 0.05, TS, x0=exp.x0,
                 options=dataclasses.replace(exp.options, input_hold="inner_loop"))
    (ev,) = [e for e in r.events if e.kind == "hold_mismatch"]
    assert "prediction_hold='v'" in ev.message and ev.step == 0
    ok = exp.run(exp.make_controller("mpc-df"))
    assert not [e for e in ok.events if e.kind == "hold_mismatch"]


def test_hold_options_are_validated():
    base = dict(Ts=TS, Np=5, Q={"y": 1.0}, R=1.0)
    with pytest.raises(UnknownOptionError, match="valid: v, u"):
        MPCDFOptions(**base, prediction_hold="w")
    with pytest.raises(ConfigurationError, match="prediction_hold is 'v'"):
        MPCDFOptions(**base, hold_update_tol=0.1)
    with pytest.raises(ConfigurationError, match=">= 0"):
        MPCDFOptions(**base, prediction_hold="u", hold_update_tol=-1.0)
    with pytest.raises(ConfigurationError, match="hold_update_tol"):
        MPCDFOptions(**base, prediction_hold="u", hold_update_tol=float("nan"))
    with pytest.raises(UnknownOptionError, match="valid: state, plan"):
        MPCDFOptions(**base, prediction_hold="u", hold_update_tol=0.1, hold_update_along="stage")
    nl = bent_drift()
    with pytest.raises(ConfigurationError, match="linear state map"):
        MPCDFController(nl, derive_flatness(nl), MPCDFOptions(**{**base, "Q": {"x1": 1.0}}, prediction_hold="u",
                                                               hold_update_tol=0.1))


def test_stacked_discretization_and_varying_prediction_equal_their_per_stage_forms(cart):
    """discretize_feedback on a stack of K equals one call per stage; varying_prediction equals the recursion
    z(k+i+1) = Ad_i z(k+i) + Bd_i v(k+i), and condensed_prediction when every stage is the same."""
    from flatmpc.controllers.mpc_df.condensing import varying_prediction

    _, maps = cart
    rng = np.random.default_rng(11)
    Np, nz = 4, 2
    K, Kd = rng.standard_normal((Np, 1, nz)) * [600.0, 4.0], rng.standard_normal((Np, 1, 1))
    st = discretize_feedback(maps, TS, K, Kd)
    for i in range(Np):
        one = discretize_feedback(maps, TS, K[i], Kd[i])
        for a, b in ((st.Ad[i], one.Ad), (st.Bd[i], one.Bd), (st.E[i], one.E)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    Phi, Psi = varying_prediction(st.Ad, st.Bd)
    z0, V = rng.standard_normal(nz), rng.standard_normal(Np)
    z, want = z0, []
    for i in range(Np):
        z = st.Ad[i] @ z + st.Bd[i] @ V[i : i + 1]
        want.append(z)
    np.testing.assert_allclose(Phi @ z0 + Psi @ V, np.concatenate(want), rtol=1e-12, atol=1e-12)
    same = discretize_feedback(maps, TS, np.repeat(K[:1], Np, axis=0), np.repeat(Kd[:1], Np, axis=0))
    for a, b in zip(varying_prediction(same.Ad, same.Bd), condensed_prediction(same.Ad[0], same.Bd[0], Np),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    D = rng.standard_normal((Np + 1, 1))
    np.testing.assert_allclose(drift_prediction(same.Ad, same.E, Np) @ D.reshape(-1),
                               drift_prediction(same.Ad[0], same.E[0], Np) @ D.reshape(-1), rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_along_the_plan_the_soft_limit_holds_closer_than_at_the_measured_state():
    """The hard case above (7 cm, 160 N, 2.2 cm): with K along the shifted plan (the default) the excess is
    far smaller than with K at the measured state for the whole horizon (measured 0.017 mm, 1 sample, against
    0.31 mm, 2 samples; NMPC-IPOPT 1 sample, under 1 um)."""
    from flatmpc.compare import compare

    exp = _base_experiment(road=Bump(height=0.07, length=1.0, speed=8.0, start=0.1),
                           limits={"F": (-160.0, 160.0), "x": (-0.022, 0.022)})
    plan = compare(exp.model, ["mpc-df"]).runs[0]
    state = compare(exp.model, ["mpc-df"], overrides={"mpc-df": {"hold_update_along": "state"}}).runs[0]
    assert plan.result.metadata["controller_prediction_hold"] == "u"
    (n_p, e_p), (n_s, e_s) = plan.violations["x"][:2], state.violations["x"][:2]
    assert n_p <= n_s and e_p < 0.25 * e_s, (plan.violations["x"], state.violations["x"])


def test_the_re_discretization_goes_with_the_limits_and_export_refuses_it():
    """The factory adds hold_update_tol only while the merged options keep QP rows; the exported C (whose data
    are the constructed prediction's) refuses it with the fix; --set takes a bare word as a string."""
    from flatmpc.cli.export import _assignment
    from flatmpc.export.extract import extract

    exp = _base_experiment()
    assert exp.make_controller("mpc-df").options.hold_update_tol is not None
    free = exp.make_controller("mpc-df", u_min=None, u_max=None, soft_constraints=())
    assert free.options.hold_update_tol is None and free.options.prediction_hold == "u"
    extract(free)  # exportable: K fixed, the drift included
    with pytest.raises(ConfigurationError, match="hold_update_tol=None"):
        extract(exp.make_controller("mpc-df", u_min=None, u_max=None, soft_constraints=(), hold_update_tol=0.05))
    assert _assignment("prediction_hold=v") == ("prediction_hold", "v")
    assert _assignment("u_min=None") == ("u_min", None) and _assignment("solver=qpsolvers:osqp")[1] == "qpsolvers:osqp"
    assert _assignment("chain_every_step=true") == ("chain_every_step", True)  # as a shell user writes it
    assert _assignment("warm_start=FALSE") == ("warm_start", False) and _assignment("scaling=True")[1] is True
    import argparse

    with pytest.raises(argparse.ArgumentTypeError, match="prediction_hold=v"):
        _assignment("v_max=1 2")


def test_an_explicit_disturbance_model_wins_over_the_scenarios():
    """highway_bump's controller options say disturbance_model='preview'; an override says otherwise (it was lost)."""
    exp = flatmpc.Experiment.from_model("quarter_car", scenario="highway_bump", duration=0.05)
    assert exp.make_controller("mpc-df").options.disturbance_model == "preview"
    assert exp.make_controller("mpc-df", disturbance_model="paper").options.disturbance_model == "paper"
    assert exp.make_controller("mpc-df-preview", disturbance_model="paper").options.disturbance_model == "paper"


def test_the_replay_tolerance_follows_the_conditioning():
    from types import SimpleNamespace

    from flatmpc.export.cgen import double_tolerance

    assert double_tolerance(SimpleNamespace(Hs=np.diag([1.0, 2.0]))) == "1e-09"
    assert float(double_tolerance(SimpleNamespace(Hs=np.diag([1.0, 1e-8])))) == pytest.approx(2.2e-7, rel=0.05)


@pytest.mark.slow
def test_the_plants_sample_along_the_plan_removes_the_linearization_residual(monkeypatch):
    """The hard case (7 cm, 160 N, 2.2 cm): with the residual of the one-sample model at the plan's stages (the
    plant's RK4 sample, RunningPrediction.apply_residual) the
    excess is 5.8e-7 m (NMPC 2.2e-7 m); without it 1.7e-5 m."""
    import flatmpc.controllers.mpc_df.prediction as prediction
    from flatmpc.compare import compare

    exp = _base_experiment(road=Bump(height=0.07, length=1.0, speed=8.0, start=0.1),
                           limits={"F": (-160.0, 160.0), "x": (-0.022, 0.022)})
    on = compare(exp.model, ["mpc-df"]).runs[0].violations["x"][1]
    monkeypatch.setattr(prediction.RunningPrediction, "_setup_residual",
                        lambda self, n: setattr(self, "residual", False))
    off = compare(exp.model, ["mpc-df"]).runs[0].violations["x"][1]
    assert on < 0.1 * off, (on, off)
    assert on < 5e-6


def test_the_residual_is_rounding_on_a_linear_plant(cart):
    """spring_cart (linear): the u-held chain is its exact zero-order hold, so the residual along the plan is only
    the RK4's error (under 1e-9 of the state's scale) and every re-discretization is skipped (K constant)."""
    system, maps = cart
    opts = MPCDFOptions(Ts=TS, Np=8, Q={"y": 1e4}, R=1e-6, prediction_hold="u", hold_update_tol=0.0,
                        disturbance_model="preview", u_min=-40.0, u_max=40.0)
    c = MPCDFController(system, maps, opts)
    assert c.pred.hold_jac is None  # dv/dx constant: no plan-mode functions, no residual
    assert c.pred.Zr is None
