"""Settling band of a setpoint that differs from the initial output only by rounding.

On the reaction-wheel pendulum of tests/natural_models (flat output the pivot momentum h, not a
state), a setpoint a couple of float spacings away from h(x0) (a value typed as a product, such as
0.0032 * 590, against the one to_flat computes from x0) is no step: the band falls back to 2 % of
|h_ref| as for a constant reference. The rounding step itself had set a band of 1e-19 N m s, and a
run that settles to 4e-7 N m s read "not settled".
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flatmpc.controllers.registry import make_controller
from flatmpc.flatness import derive_flatness
from flatmpc.metrics import tracking_metrics, tracking_table
from flatmpc.metrics.tracking import _rounding_step
from flatmpc.model_loader import load_model
from flatmpc.references import Setpoint
from flatmpc.simulation import simulate

MODEL = load_model(str(Path(__file__).with_name("natural_models") / "reaction_wheel.py"))
X0 = np.array([0.15, 0.0, 100.0])  # 0.15 rad from upright, the wheel at 100 rad/s


@pytest.fixture(scope="module")
def wheel():
    system = MODEL.system
    maps = derive_flatness(system)
    h0 = float(np.asarray(maps.to_flat(X0, np.zeros(0), system.p_default)).reshape(-1)[0])
    return system, maps, h0


def _run(wheel, h_ref: float):
    system, maps, _ = wheel
    sp = Setpoint({"h": h_ref})
    c = make_controller("dfff", system, maps, MODEL.scenario, reference=sp)
    r = simulate(system, c, None, 2.0, MODEL.scenario.Ts, x0=X0)
    return tracking_metrics(r, sp, maps).output("h"), sp, r


def test_a_setpoint_off_by_rounding_gets_the_default_band_and_settles(wheel):
    _, maps, h0 = wheel
    h_ref = h0 + 2 * float(np.spacing(h0))
    s, sp, r = _run(wheel, h_ref)
    same, _, _ = _run(wheel, h0)  # the exactly equal setpoint: the default band
    assert same.band == pytest.approx(0.02 * abs(h0))
    assert s.band == pytest.approx(same.band) and s.band == pytest.approx(0.02 * 1.2e-4 * 100.0)  # 2 % of Jw Omega
    assert math.isfinite(s.settling_time) and s.settling_time == pytest.approx(same.settling_time)
    assert abs(s.final) < s.band
    assert "not settled" not in tracking_table([("dfff", tracking_metrics(r, sp, maps))])


def test_a_real_step_still_sets_the_band(wheel):
    _, _, h0 = wheel
    s, _, _ = _run(wheel, 1.01 * h0)
    assert s.band == pytest.approx(0.02 * 0.01 * abs(h0), rel=1e-9)


def test_rounding_step_against_the_outputs_magnitude():
    assert _rounding_step(0.0, 1.888, 1.888, math.nan)
    assert _rounding_step(float(np.spacing(1.888)), 1.888 + float(np.spacing(1.888)), 1.888, math.nan)
    assert not _rounding_step(1e-9, 1.888, 1.888 + 1e-9, math.nan)
    # the range width sets the magnitude of an output near zero
    assert _rounding_step(1e-14, 1e-14, 0.0, 400.0) and not _rounding_step(1e-14, 1e-14, 0.0, math.nan)
    assert _rounding_step(math.nan, 1.0, 1.0, 2.0)  # no step to measure: as no step
