"""MPC-DF's per-step re-discretization of the u-held chain (:mod:`flatmpc.controllers.mpc_df.hold_expm`).

The generated [13/13] Pade exponential against scipy's expm: on the stages the quarter car's
``highway_bump`` re-discretizes in closed loop, on sampled states of a system of our own with a nonlinear
input map (tests/natural_models/tanh_motor.py), and through the guard's extra squarings; and the step
calls no scipy.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from flatmpc.controllers.mpc_df.hold import feedback_at, hold_generator
from flatmpc.controllers.mpc_df.hold_expm import THETA_13, HoldExponential
from flatmpc.experiment import Experiment
from flatmpc.flatness import derive_flatness

MOTOR = Path(__file__).resolve().parent / "natural_models" / "tanh_motor.py"
HOLD_SYSTEMS = Path(__file__).resolve().parent / "hold_systems.py"
RTOL = 1e-12


def _scipy_hold(maps, Ts, K, Kd):
    """The re-discretization as it was computed with scipy: the chain [e; w_z; w_v; p0; p1; q0; q1; q2]
    with the two disturbance chains apart (another generator of the same sample), one expm per stage."""
    A, B = np.asarray(maps.A, dtype=float), np.asarray(maps.B, dtype=float)
    nz, nu = B.shape
    i_z, i_v = nz, 2 * nz
    blk = [slice(i_v + j * nu, i_v + (j + 1) * nu) for j in range(6)]
    n = 2 * nz + 6 * nu
    G = np.zeros((*K.shape[:-2], n, n))
    G[..., :nz, :nz] = A + B @ K
    G[..., :nz, i_z:i_v] = A
    for j in (0, 2, 5):
        G[..., :nz, blk[j]] = B
    G[..., blk[2], blk[1]] = np.eye(nu) / Ts
    G[..., blk[4], blk[3]] = np.eye(nu) / Ts
    G[..., blk[5], blk[4]] = 2.0 * np.eye(nu) / Ts
    Ef = scipy.linalg.expm(G * Ts)
    Ad = np.eye(nz) + Ef[..., :nz, i_z:i_v]
    E = np.stack([Ef[..., :nz, blk[1]] @ Kd, Ef[..., :nz, blk[3]] @ Kd], axis=-3)
    return Ad, Ef[..., :nz, blk[0]], E


def _rel(a, b):
    """Largest difference relative to the largest entry, per stage (the arrays' own scale)."""
    axes = tuple(range(1, a.ndim))
    return float(np.max(np.max(np.abs(a - b), axis=axes) / np.max(np.abs(b), axis=axes)))


def _check_against_scipy(he, maps, Ts, K, Kd):
    h = he.discretize(K, Kd)
    Ad, Bd, E = _scipy_hold(maps, Ts, K, Kd)
    worst = {"Ad": _rel(h.Ad, Ad), "Bd": _rel(h.Bd, Bd), "E": _rel(h.E, E) if E.size else 0.0}
    G = np.broadcast_to(hold_generator(maps.A, maps.B, Ts), (K.shape[0], he.n, he.n)).copy()
    G[:, : he.nz, : he.nz] = maps.A + maps.B @ K
    worst["expm"] = _rel(he.exponentials(K), scipy.linalg.expm(G * Ts))
    assert max(worst.values()) < RTOL, worst
    return worst


def _recorded(exp):
    """The controller of ``exp`` and the (K, Kd) stacks it re-discretized at in one closed-loop run."""
    c = exp.make_controller("mpc-df")
    seen = []
    real = c.pred.hold_exp.discretize

    def record(K, Kd):
        seen.append((np.array(K), np.array(Kd)))
        return real(K, Kd)

    c.pred.hold_exp.discretize = record
    exp.run(c)
    return c, seen


@pytest.fixture(scope="module")
def highway_stages():
    """Over the first 0.3 s of highway_bump (Np = 20)."""
    exp = Experiment.from_model("quarter_car", scenario="highway_bump", duration=0.3)
    return (exp, *_recorded(exp))


def test_the_generated_exponential_equals_scipys_on_highway_bump(highway_stages):
    _, c, seen = highway_stages
    assert c.Np == 20 and c.n_hold_updates == len(seen) >= 3
    for K, Kd in seen[:: max(1, len(seen) // 3)][:3]:
        _check_against_scipy(c.pred.hold_exp, c.maps, c.options.Ts, K, Kd)
    assert c.pred.hold_exp.n_extra_squarings == 0  # the constructed squarings cover the plan's stages


def test_the_step_calls_no_scipy(highway_stages, monkeypatch):
    exp, c, _ = highway_stages

    def refuse(*args, **kwargs):
        raise AssertionError("scipy.linalg.expm called in a control step")

    monkeypatch.setattr(scipy.linalg, "expm", refuse)
    c.reset()
    exp.run(c)
    assert c.n_hold_updates > 0


def _motor():
    spec = importlib.util.spec_from_file_location("tanh_motor_expm", MOTOR)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    system = mod.build()
    return system, derive_flatness(system)


def _motor_stages(system, maps, n, seed):
    """K, Kd of the u-held sample at n states, inputs and loads drawn inside the declared ranges."""
    p = system.p_default
    rng = np.random.default_rng(seed)
    lo = np.array([s.range[0] for s in system.states])
    hi = np.array([s.range[1] for s in system.states])
    K, Kd = [], []
    for _ in range(n):
        x = rng.uniform(lo, hi)
        u, d = rng.uniform(-12.0, 12.0, 1), rng.uniform(-0.05, 0.05, maps.n_dbar)
        S, Dr = _jacobians(maps, x, d, p)
        k, kd = feedback_at(maps, x, u, d, p, S, Dr)
        K.append(k)
        Kd.append(kd)
    return np.array(K), np.array(Kd)


def _jacobians(maps, x, d, p):
    """dx/dz and dx/ddbar at (x, dbar) by the inverse-function theorem on to_flat."""
    import casadi as ca

    s = maps.system
    xs, ds = ca.SX.sym("x", s.nx), ca.SX.sym("d", maps.n_dbar)
    z = maps.to_flat(xs, ds, p)
    Jx = np.array(ca.Function("jx", [xs, ds], [ca.jacobian(z, xs)])(x, d), dtype=float)
    Jd = np.array(ca.Function("jd", [xs, ds], [ca.jacobian(z, ds)])(x, d), dtype=float)
    S = np.linalg.inv(Jx)
    return S, -S @ Jd


def test_the_generated_exponential_equals_scipys_on_a_nonlinear_input_map():
    """tests/hold_systems.py: the base-excited mass with a quadratic damper, whose within-sample feedback
    moves with the velocity, in its closed loop (zero-order hold, limits, a bump)."""
    c, seen = _recorded(Experiment.from_model(str(HOLD_SYSTEMS)))
    assert len(seen) >= 3
    K = np.concatenate([k for k, _ in seen])
    assert np.max(np.ptp(K, axis=0) / np.max(np.abs(K), axis=0)) > 0.1  # the feedback moved
    for K, Kd in seen[:: max(1, len(seen) // 3)][:3]:
        _check_against_scipy(c.pred.hold_exp, c.maps, c.options.Ts, K, Kd)


def test_the_generated_exponential_equals_scipys_on_the_motors_sampled_states():
    """tests/natural_models/tanh_motor.py (three flat coordinates, two disturbance orders) at states, inputs and
    loads drawn inside its ranges; its K does not depend on them, Kd does not either (tanh cancels in dv/dz)."""
    system, maps = _motor()
    K, Kd = _motor_stages(system, maps, 8, seed=24)
    he = HoldExponential(maps, 0.005, K[0], 8, mode="buffer")
    _check_against_scipy(he, maps, 0.005, K, Kd)


def test_the_guard_squares_where_the_generated_squarings_do_not_cover_the_norm():
    """No generated squaring and K grown 40x: the call is made at Ts / 2^j and squared j times in numpy,
    to the same accuracy."""
    system, maps = _motor()
    Ts = 0.005
    K, Kd = _motor_stages(system, maps, 4, seed=7)
    he = HoldExponential(maps, Ts, K[0], 4, mode="buffer", squarings=0)
    big = 40.0 * K
    assert float(np.max(he.norms(big))) > THETA_13
    _check_against_scipy(he, maps, Ts, big, Kd)
    assert he.n_extra_squarings > 0
