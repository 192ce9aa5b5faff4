"""The limits acceptance systems of our own (``tests/natural_models/``): they derive, verify, and
their scenarios are fair, NMPC-IPOPT holds each of them (``benchmarks/limits_acceptance.py``).

* ``cstr``: an exothermic CSTR (Arrhenius rate) whose coolant limit binds during a planned
  concentration change;
* ``tanh_motor`` / ``speed_limit``: a 4 rad step that exceeds |w| <= 8 rad/s without the soft limit;
* ``maglev`` / ``coil_start``: started at a coil current of 1 mA, where the decoupling nearly vanishes.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flatmpc.experiment import Experiment
from flatmpc.model_loader import load_model

MODELS = Path(__file__).with_name("natural_models")


def _experiment(name: str, scenario: str | None = None, **changes: object) -> Experiment:
    loaded = load_model(MODELS / f"{name}.py")
    sc = loaded.select_scenario(scenario)
    return Experiment.from_model(loaded, scenario=replace(sc, **changes) if changes else sc)


@pytest.fixture(scope="module")
def cstr() -> Experiment:
    return _experiment("cstr")


def test_cstr_derives_and_verifies_around_the_operating_point(cstr):
    exp = cstr
    ver = exp.maps.verification
    assert ver.passed, ver.message
    assert tuple(exp.maps.relative_degrees) == (2,)
    assert ver.singular_point is None and ver.decoupling_ratio > 1e-3
    # the operating point is a steady state: c_A' = T' = 0 at c_A = 0.5 mol/L, T = 350 K, T_c = 300 K
    xdot = exp.system.f(x=[0.5, 350.0], u=[300.0], d=np.zeros(0), p=exp.system.p_default)["xdot"]
    assert np.all(np.abs(np.asarray(xdot, dtype=float).ravel()) < 1e-4 * np.array([1.0, 350.0]))


def test_cstr_nmpc_holds_the_reactor_while_the_coolant_limit_binds(cstr):
    exp = cstr
    res = exp.run("nmpc-ipopt")
    lo, hi = exp.limits.names["Tc"]
    u, T = res.u[:, 0], res.x[:, 1]
    assert np.all((u >= lo - 1e-9) & (u <= hi + 1e-9))
    assert np.sum(u >= hi - 1e-6) >= 5 and np.sum(u <= lo + 1e-6) >= 5  # both sides bind during the change
    assert T.max() < 362.0  # no runaway
    assert res.x[-1, 0] == pytest.approx(0.4, abs=2e-3) and res.x[-1, 1] == pytest.approx(355.77, abs=0.2)


def test_tanh_motor_speed_limit_holds_under_nmpc_and_would_be_exceeded_without_it():
    exp = _experiment("tanh_motor", "speed_limit", Np=10, duration=0.4)
    w = exp.run("nmpc-ipopt").x[:, 1]
    assert np.abs(w).max() <= 8.0 + 1e-4
    free = _experiment("tanh_motor", "speed_limit", Np=10, duration=0.2, limits={"u": (-12.0, 12.0)})
    assert np.abs(free.run("nmpc-ipopt").x[:, 1]).max() > 12.0


def test_tanh_motor_default_scenario_is_unchanged():
    sc = load_model(MODELS / "tanh_motor.py").scenario
    assert sc.reference is None and dict(sc.limits) == {"u": (-12.0, 12.0)} and sc.x0 == {"theta": 1.0}


def test_maglev_coil_start_is_near_singular_and_nmpc_lifts_the_ball():
    exp = _experiment("maglev", "coil_start")
    i0 = exp.x0[2]
    assert 0 < i0 < exp.system.states[2].range[0]  # starts outside the box, next to the singular set i = 0
    res = exp.run("nmpc-ipopt")
    x = res.x[:, 0]
    assert np.all((x > 0.004) & (x < 0.02))
    assert x[-1] == pytest.approx(0.01, abs=5e-4)
