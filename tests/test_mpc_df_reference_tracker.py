"""MPC-DF's reference tracker alone (``controllers/mpc_df/references.ReferenceTracker``), then in its controller.

The tracker owns the reference's runtime state: both horizon readers write one buffer [Zref; Vref],
a linear state map's terms are ``K [Zref; Vref]``, a nonlinear one's x_ref = from_flat(z_ref). Checked
against the reference's own values on the quarter car (linear state map) and the tests' cubic valve
(nonlinear state map, singular at x = 0, so the setpoints carry the operating point).
"""

from __future__ import annotations

import numpy as np
import pytest
from references_systems import build_cubic_valve

from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions
from flatmpc.controllers.mpc_df.references import ReferenceTracker
from flatmpc.flatness import derive_flatness
from flatmpc.references import Setpoint

TS, NP = 0.05, 6
STEP = Setpoint({"y": [(0.0, 1.0), (0.2, 2.0)]})  # steps inside the first horizon
FLAT = Setpoint({"y": 1.5})


@pytest.fixture(scope="module")
def valve():
    system = build_cubic_valve()
    return system, derive_flatness(system)


def _tracker(maps, reference, linear: bool, p) -> ReferenceTracker:
    return ReferenceTracker(reference.bind(maps), TS, NP, maps.nz, len(maps.v_names), linear=linear, maps=maps,
                            p=p, fast_mode="buffer", preview_states=False, n_dbar=0)


def test_the_readers_write_one_buffer_at_the_documented_times(valve):
    system, maps = valve
    tr = _tracker(maps, STEP, True, system.p_default)
    bound = STEP.bind(maps)
    Z, V = np.zeros((NP, maps.nz)), np.zeros((NP, 1))
    bound.fill(TS * np.arange(1, NP + 1), Z, np.zeros((NP, 1)))  # z_ref at t + i Ts, i = 1..Np
    bound.fill(TS * (np.arange(NP) + 0.5), np.zeros((NP, maps.nz)), V)  # v_ref at the hold intervals' middles
    np.testing.assert_array_equal(tr.Z, Z)
    np.testing.assert_array_equal(tr.V, V.reshape(-1))
    np.testing.assert_array_equal(tr.buf, np.concatenate([Z.reshape(-1), V.reshape(-1)]))
    assert np.shares_memory(tr.Z, tr.buf) and np.shares_memory(tr.V, tr.buf)
    assert tr.live  # a stepped setpoint moves
    assert tr.update(0.5)  # the step leaves the horizon: the buffer changes
    np.testing.assert_allclose(tr.Z[:, 0], 2.0)
    assert not tr.update(0.55)  # constant over the whole horizon since the last read: nothing read
    np.testing.assert_array_equal(tr.warm_start(np.full(NP, 2.0)), tr.V / 2.0)


def test_a_constant_reference_is_read_once(valve):
    system, maps = valve
    tr = _tracker(maps, FLAT, True, system.p_default)
    assert not tr.live and not tr.update(3.0)
    np.testing.assert_allclose(tr.Z[:, 0], 1.5)


def test_linear_terms_are_K_times_the_buffer(valve):
    system, maps = valve
    tr = _tracker(maps, STEP, True, system.p_default)
    NU = NP
    rng = np.random.default_rng(7)
    WQS, Rbar = rng.normal(size=(NU, NP * maps.nz)), np.diag(rng.uniform(0.5, 2.0, NU))
    Dv, c = rng.uniform(0.5, 2.0, NU), 3.0
    tr.set_terms(WQS, Rbar, Dv, c)
    g = -(Dv[:, None] * np.hstack([WQS, Rbar])) / c @ tr.buf
    np.testing.assert_allclose(tr.g, g, rtol=1e-14, atol=1e-14)
    tr.update(0.5)
    tr.refresh_terms()  # the moved horizon
    np.testing.assert_allclose(tr.g, -(Dv[:, None] * np.hstack([WQS, Rbar])) / c @ tr.buf, rtol=1e-14, atol=1e-14)


def test_nonlinear_states_are_from_flat_of_the_horizon_and_bind_to_a_buffer(valve):
    system, maps = valve
    p = system.p_default
    tr = _tracker(maps, STEP, False, p)
    assert tr.g is None and tr.X.shape == (NP, maps.nz)
    tr.fill_states(None)
    for i in range(NP):
        x = np.asarray(maps.from_flat(tr.Z[i], np.zeros(maps.n_dbar), p)).reshape(-1)
        np.testing.assert_allclose(tr.X[i], x, rtol=1e-10)
    out = np.zeros((NP, maps.nz))
    tr.bind_states(out)
    np.testing.assert_array_equal(out, tr.X)
    tr.update(0.5)
    tr.fill_states(None)
    assert tr.X is out  # x_ref is written into the bound buffer from now on
    np.testing.assert_allclose(out[:, 1], np.asarray(maps.from_flat(tr.Z[0], np.zeros(maps.n_dbar), p))[1, 0])


@pytest.mark.parametrize("reference", [STEP, FLAT], ids=["step", "constant"])
def test_the_controller_owns_one_tracker(valve, reference):
    system, maps = valve
    c = MPCDFController(system, maps, MPCDFOptions(Ts=TS, Np=NP, Q={"q": 1.0}, R=1e-2, reference=reference,
                                                   engine="python"))
    tr = c._tracker
    assert isinstance(tr, ReferenceTracker) and tr.moves == (reference is STEP)
    assert tr.holds_dbar and tr.live  # x_ref follows the valve's inflow disturbance, held over the horizon
    x0 = reference.bind(maps).x(0.0, dbar=np.zeros(maps.n_dbar))
    c.step(0.0, x0, np.zeros(maps.n_dbar), np.zeros((0, maps.n_dbar)))
    np.testing.assert_allclose(tr.X[0], reference.bind(maps).x(TS, dbar=np.zeros(maps.n_dbar)), rtol=1e-9)
    c.reset()
    assert c._tracker is tr  # what the reference reads is its own, not the runtime's: kept over a reset


@pytest.mark.parametrize("engine", ["python", pytest.param("c", marks=[pytest.mark.slow, pytest.mark.compiled])])
@pytest.mark.parametrize("limits", [False, True], ids=["state", "plan"])
def test_a_constant_disturbance_leaves_no_offset(valve, engine, limits):
    """The valve at a 1.5 m setpoint with a constant 0.04 m/s inflow and the opening weighted too: x_ref and the
    cost's prediction see the same (held) disturbance, so MPC-DF settles on the setpoint (x_ref at dbar = 0 had
    left 1.5 cm with input limits, 0.35 mm without, measured) with its default disturbance model, on the
    linearization at the state (no rows) and along the plan (input limits), in Python and in C."""
    from references_systems import ConstantDisturbance

    from flatmpc.simulation import simulate

    system, maps = valve
    ref, w = Setpoint({"y": 1.5}), 0.04
    kw = {"u_min": [0.0], "u_max": [10.0]} if limits else {}
    c = MPCDFController(system, maps, MPCDFOptions(Ts=TS, Np=20, Q={"q": 1.0, "s": 1.0}, R=1e-2, reference=ref,
                                                   engine=engine, **kw))
    assert c.linearization == ("plan" if limits else "state") and c.options.disturbance_model == "paper"
    x0 = ref.bind(maps).x(0.0, dbar=np.array([w, 0.0])) * np.array([1.0, 0.8])
    r = simulate(system, c, ConstantDisturbance(w), 30.0, TS, x0=x0)
    assert abs(r.x[-1, 1] - 1.5) <= 1e-9, r.x[-1]
