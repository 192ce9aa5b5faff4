"""MPC-DF's safe input where the input map is singular: toward the current target, not the one at t = 0.

tests/natural_models/series_field_motor.py (series-wound motor, decoupling 2 Kf i / (J L), zero at
i = 0): the scenario steps the speed 100 -> 130 -> 60 rad/s; coasting down to 60 rad/s the current
decays to ~1e-6 A, where the input map is singular. The plant law's target there is the setpoint
at t (60 rad/s), and where the plan asks for less voltage (the coast) the last input is held: no
voltage pulse toward the 100 rad/s operating point of t = 0 (13 V, measured before).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flatmpc import Experiment
from flatmpc.compiled.codegen import find_compiler

MOTOR = str(Path(__file__).with_name("natural_models") / "series_field_motor.py")
J_, KF, R_, B, FC, WS, C0, W0 = 0.01, 0.02, 0.5, 1e-3, 0.1, 0.5, 0.05, 50.0  # the model file's values


def steady(w: float) -> tuple[float, float]:
    """(i, u) that hold the speed w [rad/s] (the model's equations at rest)."""
    i = math.sqrt((B * w + FC * math.tanh(w / WS) + C0 * (math.exp(w / W0) - 1)) / KF)
    return i, R_ * i + KF * i * w


@pytest.fixture(scope="module")
def exp() -> Experiment:
    return Experiment.from_model(MOTOR)


def test_target_law_is_the_plant_lqr_about_the_reference_at_t(exp: Experiment) -> None:
    c = exp.make_controller("mpc-df")
    g, K = c._guard, c._laws.K_x
    assert K is not None
    x = np.array([93.0, 2e-6])  # coasting above the 60 rad/s setpoint of t > 1.5 s
    z, v = c._fallback_target(2.0)
    out = np.full(1, np.nan)  # the input map's request: not finite (no direction)
    assert g.target_law(x, z, v, np.zeros(8), K, out, None) == "target"
    i60, u60 = steady(60.0)
    expected = u60 - float((K @ (x - np.array([60.0, i60])))[0])
    assert out[0] == pytest.approx(expected, rel=1e-9)
    _, u100 = steady(100.0)  # the law at t = 0's operating point (the one applied before)
    assert float(c._laws.u_eq[0]) == pytest.approx(u100, rel=1e-9)
    assert out[0] < u100 - 5.0
    # a request below the last input (the plan coasts): the last input, clipped to the limits
    out[:] = -50.0
    assert g.target_law(x, z, v, np.zeros(8), K, out, np.array([0.0])) == "last"
    assert out[0] == 0.0
    # a request above it, toward the target's law: the law
    out[:] = 50.0
    assert g.target_law(x, z, v, np.zeros(8), K, out, np.array([0.0])) == "target"
    assert out[0] == pytest.approx(expected, rel=1e-9)


@pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")
@pytest.mark.slow  # its C step's compile and a 600-step closed loop: 7-11 s
@pytest.mark.compiled  # the C step meets the singular point while it coasts (88 steps); the Python step's
# closed loop, which differs from it near the singular set by the samples' NaN-ness at rounding, does not
def test_no_voltage_pulse_while_coasting_at_the_singular_point() -> None:
    exp = Experiment.from_model(MOTOR)
    res = exp.run(exp.make_controller("mpc-df", engine="c"))
    t, w, u = res.t[: res.n_steps], res.x[: res.n_steps, 0], res.u[:, 0]
    singular = sorted({e.step for e in res.events if e.kind == "singular"})
    coasting = [k for k in singular if t[k] > 1.5 and w[k] > 65.0]  # well above: the plan coasts
    assert coasting  # the scenario meets the singular point while it coasts
    for k in coasting:  # the last input held (0 V), never the t = 0 law's ~13 V
        assert u[k] <= u[k - 1] + 1e-12, (k, t[k], w[k], u[k])
    assert res.x[-1, 0] == pytest.approx(60.0, abs=2.0)  # it leaves the singular point where it must


def test_cold_start_still_leaves_the_singular_point() -> None:
    e = Experiment.from_model(MOTOR, scenario="cold_start", duration=1.0)
    res = e.run(e.make_controller("mpc-df"))
    assert res.u[0, 0] > 1.0  # at i = 0 the plant law about the target, not the last input (none)
    assert res.x[-1, 0] == pytest.approx(100.0, abs=2.0)
