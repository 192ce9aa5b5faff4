"""MPC-DF's u-held prediction on the plant's own samples (:mod:`flatmpc.controllers.mpc_df.plan_sample`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.controllers.mpc_df.plan_sample import SUBSTEPS, PlanSample, supported
from flatmpc.experiment import Experiment
from flatmpc.simulation.integrator import make_rk4, stage_offsets

MODELS = Path(__file__).with_name("natural_models")


def _exp(name: str, scenario: str, duration: float) -> Experiment:
    return Experiment.from_model(str(MODELS / f"{name}.py"), scenario=scenario, duration=duration)


@pytest.fixture(scope="module")
def motor() -> Experiment:
    return _exp("tanh_motor", "speed_limit", 0.6)


@pytest.fixture(scope="module")
def maglev() -> Experiment:
    return _exp("maglev", "coil_start", 0.3)


def _cubic_hermite(d0: np.ndarray, d1: np.ndarray, nd: int, Ts: float, s: np.ndarray) -> np.ndarray:
    """d (nd, len(s)) at s in [0, 1] of a sample from dbar = [d, d'] at its ends: the cubic Hermite polynomial."""
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    return (np.outer(d0[:nd], h00) + Ts * np.outer(d0[nd:2 * nd], h10) + np.outer(d1[:nd], h01)
            + Ts * np.outer(d1[nd:2 * nd], h11))


@pytest.mark.parametrize("preview", [True, False], ids=["preview", "held"])
@pytest.mark.parametrize("case", ["motor", "maglev"])
def test_samples_are_the_plants_and_their_jacobian_is_exact(case: str, preview: bool,
                                                            request: pytest.FixtureRequest) -> None:
    """X is the simulator's RK4 under u_i = input_map(x_i, v_i, dbar_i) held, the disturbance moving inside the
    sample: with the preview the cubic Hermite polynomial through d, d' at dbar_i and dbar_{i+1}, without it the
    Taylor line d + d' t of dbar_i (the motor's load torque; the maglev has none); W3 the central differences of X
    in V (tanh friction at rest and a coil current near 0 are where the chain's slope is wrong)."""
    exp: Experiment = request.getfixturevalue(case)
    maps, s = exp.maps, exp.system
    p = s.p_default
    Np, Ts = 6, exp.scenario.Ts
    assert supported(maps) is None
    ps = PlanSample(maps, Ts, Np, p, "buffer", preview=preview)
    rng = np.random.default_rng(7)
    x0 = np.array([0.0, 0.0, 0.0]) if case == "motor" else np.array([0.012, 0.0, 0.05])
    V = rng.uniform(-1.0, 1.0, Np * s.nu) * (200.0 if case == "motor" else 20.0)
    D = rng.uniform(-0.01, 0.01, (Np + 1, maps.n_dbar))
    D[:, s.nd:] *= 50.0  # d' of the order of d / Ts: the move inside a sample is as large as d itself
    X, W3 = ps(x0, V, D)
    plant = make_rk4(s, Ts, SUBSTEPS)
    taus = stage_offsets(Ts, SUBSTEPS) / Ts
    xi = x0
    for i in range(Np):
        u = np.asarray(maps.input_map(xi, V[i * s.nu : (i + 1) * s.nu], D[i], p), dtype=float).reshape(-1)
        if not s.nd:
            d = np.zeros((0, 2 * SUBSTEPS + 1))
        elif preview:
            d = _cubic_hermite(D[i], D[i + 1], s.nd, Ts, taus)
        else:
            d = D[i, : s.nd][:, None] + np.outer(D[i, s.nd : 2 * s.nd], Ts * taus)
        xi = np.asarray(plant(xi, u, d, p), dtype=float).reshape(-1)
        np.testing.assert_allclose(X[i], xi, rtol=1e-12, atol=1e-14)
    for j in range(V.size):
        h = 1e-6 * max(1.0, abs(V[j]))
        Vp, Vm = V.copy(), V.copy()
        Vp[j] += h
        Vm[j] -= h
        fd = (ps(x0, Vp, D)[0] - ps(x0, Vm, D)[0]) / (2 * h)
        np.testing.assert_allclose(W3[:, :, j], fd, rtol=1e-5, atol=1e-7 * np.max(np.abs(W3)))
    W4 = W3.reshape(Np, s.nx, Np, s.nu).transpose(0, 2, 1, 3)  # (stage i, input j, ...): x(k+i+1) from v_0..v_i
    assert np.all(W4[np.arange(Np)[:, None] < np.arange(Np)[None, :]] == 0.0)


def test_without_the_preview_the_samples_hold_where_the_first_sample_ends(motor: Experiment) -> None:
    """The current dbar = [d, d'] without the preview: the samples' dbar_0 is it, dbar_1 .. dbar_Np hold d + d' Ts
    with d' = 0 (one disturbance the samples and their inputs agree on); with the preview the horizon's rows."""
    maps = motor.maps
    Np, Ts = 4, motor.scenario.Ts
    dbar = np.array([0.02, 0.3])
    held = PlanSample(maps, Ts, Np, motor.system.p_default, "buffer", preview=False).disturbance(dbar, None)
    np.testing.assert_array_equal(held[0], dbar)
    np.testing.assert_allclose(held[1:], np.tile([0.02 + 0.3 * Ts, 0.0], (Np, 1)), rtol=1e-15)
    D = np.arange(2.0 * Np).reshape(Np, 2)
    ahead = PlanSample(maps, Ts, Np, motor.system.p_default, "buffer", preview=True).disturbance(dbar, D)
    np.testing.assert_array_equal(ahead, np.vstack([dbar, D]))


def test_the_first_input_from_a_singular_start_is_nmpcs(maglev: Experiment) -> None:
    """Coil switched on at 1 mA (the current rises a thousandfold inside the first sample): MPC-DF's first
    input is NMPC-IPOPT's to 1 % (the chain linearized at the sample's start put it on the 30 V limit, 8 %
    above NMPC's)."""
    sc = maglev.scenario
    x0 = np.array([sc.x0["x"], sc.x0["v"], sc.x0["i"]])
    us = {}
    for name in ("mpc-df", "nmpc-ipopt"):
        c = maglev.make_controller(name, Np=10)
        nb = getattr(c, "n_dbar", 0)
        us[name] = float(np.asarray(c.step(0.0, x0, np.zeros(nb), np.zeros((c.n_preview, nb)))).reshape(-1)[0])
    assert maglev.make_controller("mpc-df", Np=10)._plan_sample is not None
    assert abs(us["mpc-df"] - us["nmpc-ipopt"]) <= 0.01 * abs(us["nmpc-ipopt"]), us
