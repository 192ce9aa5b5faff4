"""Tracking metrics: error peak/RMS, settling time, tracking cost (checked by hand on the tests' own system)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from references_systems import build_cubic_valve

from flatmpc.controllers.registry import make_controller
from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.flatness import derive_flatness
from flatmpc.metrics import tracking_cost, tracking_metrics, tracking_table
from flatmpc.references import Setpoint, plan_point_to_point
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.simulation import simulate

STEP = Setpoint({"y": [(0.0, 1.0), (0.5, 2.0)]})


@pytest.fixture(scope="module")
def setup():
    system = build_cubic_valve()
    maps = derive_flatness(system)
    sc = Scenario(cost=CostWeights(Q={"q": 1.0}, R=1e-2), Ts=0.05, Np=10, duration=3.0, dfff_bandwidth=3.0,
                  reference=STEP)
    x0 = STEP.bind(maps).x(0.0)
    runs = {name: simulate(system, make_controller(name, system, maps, sc), None, 3.0, 0.05, x0=x0)
            for name in ("dfff", "mpc-df")}
    return system, maps, sc, runs


def test_peak_rms_and_settling_by_hand(setup):
    _, maps, _, runs = setup
    r = runs["dfff"]
    tm = tracking_metrics(r, STEP, maps, band=0.02)
    s = tm.output("y")
    e = r.x[:, 1] - np.where(r.t >= 0.5, 2.0, 1.0)
    assert s.peak == pytest.approx(np.max(np.abs(e))) and s.rms == pytest.approx(np.sqrt(np.mean(e**2)))
    assert s.peak == pytest.approx(1.0)  # the jump itself
    assert s.since == 0.5 and s.band == pytest.approx(0.02) and s.unit == "m"
    outside = np.nonzero((np.abs(e) > 0.02) & (r.t >= 0.5))[0]
    assert s.settling_time == pytest.approx(r.t[outside[-1] + 1] - 0.5)
    assert 0.5 < s.settling_time < 2.5
    # a tighter absolute band settles later; skip drops the jump from the peak
    tight = tracking_metrics(r, STEP, maps, band_abs={"y": 1e-3}).output("y")
    assert tight.band == 1e-3 and tight.settling_time > s.settling_time
    assert tracking_metrics(r, STEP, maps, skip=2.5).output("y").peak < 0.02


def test_not_settled_and_no_step(setup):
    system, maps, sc, _ = setup
    short = simulate(system, make_controller("dfff", system, maps, sc), None, 0.7, 0.05, x0=STEP.bind(maps).x(0.0))
    assert tracking_metrics(short, STEP, maps).output("y").settling_time == math.inf
    flat = Setpoint({"y": 1.0})
    r = simulate(system, make_controller("dfff", system, maps, sc, reference=flat), None, 0.5, 0.05,
                 x0=flat.bind(maps).x(0.0))
    s = tracking_metrics(r, flat, maps).output("y")
    # no step: the band is 2 % of the output's range (0.1..4 m), settled from the start
    assert s.settling_time == 0.0 and s.band == pytest.approx(0.02 * 3.9) and s.peak < 1e-9


def test_tracking_cost_by_hand_and_for_a_plan(setup):
    system, maps, sc, runs = setup
    r = runs["mpc-df"]
    n = r.u.shape[0]
    b = STEP.bind(maps)
    xr = b.x(r.t[:n])
    J = np.sum((r.x[:n, 1] - xr[:, 1]) ** 2) + 1e-2 * np.sum(r.v[:, 0] ** 2)
    assert tracking_cost(r, STEP, maps, {"q": 1.0}, 1e-2) == pytest.approx(J, rel=1e-12)
    # without v in the result (NMPC-like), v comes from flat_input of the logged u: same numbers for MPC-DF
    from dataclasses import replace

    assert tracking_cost(replace(r, v=None), STEP, maps, {"q": 1.0}, 1e-2) == pytest.approx(J, rel=1e-6)
    plan = plan_point_to_point(maps, {"y": 1.0}, {"y": 2.0}, T=1.0, t0=0.5)
    rp = simulate(system, make_controller("mpc-df", system, maps, sc, reference=plan), None, 3.0, 0.05,
                  x0=plan.x(0.0))
    assert tracking_cost(rp, plan, maps, {"q": 1.0}, 1e-2) < 0.05 * J  # a planned motion is far cheaper to track
    assert tracking_metrics(rp, plan, maps).output("y").since == 0.5


def test_table_and_bad_arguments(setup):
    _, maps, _, runs = setup
    rows = [(k, tracking_metrics(r, STEP, maps)) for k, r in runs.items()]
    text = tracking_table(rows)
    assert "settling [s]" in text and "dfff" in text and "mpc-df" in text and text.count("\n") == 3
    assert rows[0][1].as_dict()["outputs"][0]["output"] == "y"
    with pytest.raises(ConfigurationError, match="band must be a fraction"):
        tracking_metrics(runs["dfff"], STEP, maps, band=2.0)
    with pytest.raises(UnknownOptionError, match="flat output in band_abs"):
        tracking_metrics(runs["dfff"], STEP, maps, band_abs={"q": 0.1})
    with pytest.raises(ConfigurationError, match="expected a reference"):
        tracking_metrics(runs["dfff"], {"y": 1.0}, maps)


def test_disturbance_orders_beyond_the_logged_ones_are_differenced():
    """Maps that need d''' (a relative degree 4 chain with a disturbance on its first state): the result logs d,
    d', d''; the metrics difference d'' over t (exact for a cubic d(t) = t^3: d''' = 6)."""
    from types import SimpleNamespace

    from flatmpc.metrics.tracking import _dbar

    t = np.linspace(0.0, 1.0, 11)
    d = np.stack([t**3, 3 * t**2, 6 * t], axis=1)[:, :, None]  # (N+1, 3, nd = 1)
    res = SimpleNamespace(x=np.zeros((t.size, 2)), t=t, d=d)
    out = _dbar(res, SimpleNamespace(n_dbar_orders=4))
    assert out.shape == (t.size, 4)
    np.testing.assert_allclose(out[:, :3], d[:, :, 0], rtol=0, atol=0)
    np.testing.assert_allclose(out[:, 3], 6.0, rtol=1e-12)
