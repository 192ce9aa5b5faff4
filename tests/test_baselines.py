"""Passive, skyhook and LQR baselines: their laws, the LQR design, and the ISO 8608 physics check."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg

from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.baselines import (
    LQRController,
    LQROptions,
    SkyhookController,
    SkyhookOptions,
    discretize,
    linearize,
    make_lqr,
    make_passive,
    make_skyhook,
)
from flatmpc.controllers.registry import make_controller
from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.roads import make_road
from flatmpc.simulation import simulate

MS, MU, KS, CS, KT = 216.75, 28.85, 21700.0, 1200.0, 184000.0

COMFORT_LQR = {"quantity_weights": {"chassis_acceleration": 1.0}}
"""Comfort-oriented LQR: zs''^2 weighted as (1 m/s^2)^-2, Bryson style (ISO 2631-1 calls ~1 m/s^2 RMS
'fairly uncomfortable'), on top of the scenario's Q and the Bryson input weight 1/3000^2 N^-2."""


@pytest.fixture(scope="module")
def qc(loaded_model):
    return loaded_model("quarter_car")


def test_passive_and_skyhook_laws(qc):
    sys_ = qc.system
    x = np.array([0.01, 0.2, -0.01, 0.5])
    assert make_passive(sys_, None, qc.scenario).step(0.0, x, np.zeros(1), np.zeros((0, 1))).tolist() == [0.0]
    sky = make_skyhook(sys_, None, qc.scenario)
    assert sky.options.c_sky == 2500.0  # from scenario.controller_options["skyhook"]
    assert sky.step(0.0, x, np.zeros(1), np.zeros((0, 1))).tolist() == [-2500.0 * 0.2]
    clipped = SkyhookController(sys_, SkyhookOptions(c_sky=1e5, u_limits=(-3000.0, 3000.0)))
    assert clipped.step(0.0, x, np.zeros(1), np.zeros((0, 1))).tolist() == [-3000.0]
    assert clipped.last_status == StepStatus.SATURATED
    with pytest.raises(UnknownOptionError, match="zs, vs, zu, vu"):
        SkyhookController(sys_, SkyhookOptions(c_sky=1.0, velocity_state="v_s"))
    with pytest.raises(ConfigurationError):
        SkyhookOptions(c_sky=-1.0)
    with pytest.raises(UnknownOptionError, match="valid: c_sky, velocity_state, input_name, u_limits"):
        make_skyhook(sys_, None, qc.scenario, solver="daqp")


def test_linearization_matches_the_paper_model(qc):
    A, B, E = linearize(qc.system)
    expected = np.array([
        [0, 1, 0, 0],
        [-KS / MS, -CS / MS, KS / MS, CS / MS],
        [0, 0, 0, 1],
        [KS / MU, CS / MU, -(KS + KT) / MU, -CS / MU],
    ])
    np.testing.assert_allclose(A, expected, rtol=1e-14)
    np.testing.assert_allclose(B.ravel(), [0, 1 / MS, 0, -1 / MU], rtol=1e-14)
    np.testing.assert_allclose(E.ravel(), [0, 0, 0, KT / MU], rtol=1e-14)


def test_lqr_gain_solves_the_riccati_equation(qc):
    # Plain state weights only (the scenario adds a chassis-acceleration weight, tested below).
    ctrl = make_lqr(qc.system, None, qc.scenario, quantity_weights={})
    A, B, _ = linearize(qc.system)
    Ad, Bd = discretize(A, B, qc.scenario.Ts)
    np.testing.assert_allclose(Ad, scipy.linalg.expm(A * qc.scenario.Ts), rtol=1e-12)
    Q = qc.scenario.cost.Q_matrix(qc.system.state_names)
    R = np.array([[1.0 / 3000.0**2]])  # Bryson default from the actuator range
    P = ctrl.P
    residual = Ad.T @ P @ Ad - P - Ad.T @ P @ Bd @ np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad) + Q
    assert np.max(np.abs(residual)) < 1e-8 * np.max(np.abs(P))
    assert np.all(np.abs(ctrl.closed_loop_poles) < 1.0)
    x = np.array([0.01, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(ctrl.step(0.0, x, np.zeros(1), np.zeros((0, 1))), -ctrl.K @ x)


def test_lqr_options(qc):
    with pytest.raises(UnknownOptionError, match=r"state in LQROptions\.Q"):
        LQRController(qc.system, LQROptions(Ts=0.005, Q={"zz": 1.0}))
    with pytest.raises(UnknownOptionError, match="quantity"):
        LQRController(qc.system, LQROptions(Ts=0.005, Q={"zs": 1.0}, quantity_weights={"comfort": 1.0}))
    with pytest.raises(ConfigurationError):
        LQROptions(Ts=0.005, Q={"zs": 1.0}, R_u=0.0)
    clip = make_lqr(qc.system, None, qc.scenario, u_limits=(-10.0, 10.0))
    assert abs(clip.step(0.0, np.array([0.05, 0, 0, 0]), np.zeros(1), np.zeros((0, 1)))[0]) == 10.0
    assert clip.last_status == StepStatus.SATURATED


def test_skyhook_and_lqr_beat_passive_on_iso8608_class_c(qc):
    """RMS chassis acceleration over 10 s of an ISO 8608 class C road at 20 m/s (seed 0).

    Measured: passive 1.75, skyhook (2500 N s/m) 1.54, comfort LQR 1.04 m/s^2. Skyhook adds
    absolute damping at the 1.6 Hz body resonance; the LQR weighs zs'' directly.
    """
    road = make_road("iso8608:C", speed=20.0, duration=12.0, seed=0)
    scen = dataclasses.replace(qc.scenario, controller_options={**qc.scenario.controller_options, "lqr": COMFORT_LQR})
    rms = {}
    for name in ("passive", "skyhook", "lqr"):
        ctrl = make_controller(name, qc.system, None, scen)
        res = simulate(qc.system, ctrl, road, 10.0, 0.005)
        rms[name] = float(np.sqrt(np.mean(res.quantity("chassis_acceleration") ** 2)))
        assert np.max(np.abs(res.u)) <= 3000.0  # within the actuator's range without clipping
    assert 1.0 < rms["passive"] < 3.0  # a class C road at 20 m/s is a rough ride, not a broken plant
    assert rms["skyhook"] < 0.95 * rms["passive"]
    assert rms["lqr"] < 0.75 * rms["passive"]


def test_lqr_per_input_limits_on_two_input_system(tmp_path):
    """A 2-input system with different limits per input (fx -4..4, fy 0..18): LQR clips each input to its own."""
    from controller_systems import model_file

    from flatmpc import Experiment
    from flatmpc.controllers.baselines import LQROptions
    from flatmpc.errors import ConfigurationError, DimensionError
    from flatmpc.references import Setpoint

    exp = Experiment.from_model(model_file("skid", tmp_path), duration=1.0)
    r = exp.run("lqr", reference=Setpoint({"X": 1.0, "Y": 0.5}))
    assert r.u[:, 0].min() >= -4.0 and r.u[:, 0].max() == pytest.approx(4.0)  # fx binds at its own limit
    assert r.u[:, 1].min() >= 0.0 and r.u[:, 1].max() <= 18.0
    assert r.u[:, 1].max() > 4.0  # fy is not clipped to fx's limits
    assert any(e.kind == "saturated" for e in r.events)
    assert LQROptions(Ts=0.02, Q={}, u_limits=[(-1, 1), (0, 2)]).u_limits == ((-1.0, 1.0), (0.0, 2.0))
    with pytest.raises(ConfigurationError, match="u_min < u_max"):
        LQROptions(Ts=0.02, Q={}, u_limits=[(-1, 1), (3, 2)])
    with pytest.raises(DimensionError, match="one per input"):
        exp.run("lqr", u_limits=[(-1, 1), (0, 2), (0, 3)])


def test_passive_holds_the_nearest_input_inside_the_limits() -> None:
    """u = 0 outside the limits (a flow that may not go below 0.05): passive holds 0.05, one 'saturated' event;
    inside them (the quarter car's +-1500 N) it is 0 and says nothing."""
    from flatmpc.controllers.base import StepStatus
    from flatmpc.controllers.baselines.passive import PassiveController, PassiveOptions
    from flatmpc.model_loader import load_model

    s = load_model("quarter_car").system
    c = PassiveController(s, PassiveOptions(u_limits=(50.0, 1500.0)))
    x, d = np.zeros(4), np.zeros(1)
    for k in range(3):
        u = c.step(0.005 * k, x, d, np.zeros((0, 1)))
        assert u.tolist() == [50.0] and c.last_status is StepStatus.SATURATED
    assert [e.kind for e in c.events] == ["saturated"]
    c.reset()
    assert c.events == [] and c.step(0.0, x, d, np.zeros((0, 1))).tolist() == [50.0] and len(c.events) == 1
    free = PassiveController(s, PassiveOptions(u_limits=(-1500.0, 1500.0)))
    assert free.step(0.0, x, d, np.zeros((0, 1))).tolist() == [0.0] and free.events == []
