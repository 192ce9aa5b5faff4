"""NMPC-IPOPT at a singular point of the flat input map (a series-wound motor at standstill).

tests/natural_models/series_field_motor.py: the decoupling d w''/du = 2 Kf i / (J L) vanishes at
i = 0. With ``decision="u"`` the NLP never evaluates the input map, so a solved u must be applied
there (the singular guard protects the input map's evaluations only); with ``decision="v"`` the NLP
holds u_0 = input_map(x_0, v_0), undefined at i = 0, and the failed step's event says so and what
to do. The factory's ``decision="auto"`` takes u where the scenario starts on the singular set.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flatmpc import Experiment
from flatmpc.controllers.base import StepStatus

MOTOR = str(Path(__file__).with_name("natural_models") / "series_field_motor.py")


def test_decision_u_starts_the_motor_from_standstill() -> None:
    exp = Experiment.from_model(MOTOR, scenario="cold_start", duration=0.5)
    ctrl = exp.make_controller("nmpc-ipopt", decision="u")
    res = exp.run(ctrl)
    assert ctrl.decision == "u"
    kinds = {e.kind for e in res.events}
    assert "singular" not in kinds and "fallback" not in kinds
    assert not np.any(res.status == int(StepStatus.FALLBACK))
    assert res.u[0, 0] > 1.0  # a voltage at standstill, not the last input (none: 0 V)
    assert res.x[-1, 0] > 50.0  # the speed toward its 100 rad/s setpoint (held at 0 before)


def test_auto_takes_decision_u_at_a_singular_start() -> None:
    exp = Experiment.from_model(MOTOR, scenario="cold_start", duration=0.1)
    ctrl = exp.make_controller("nmpc-ipopt")
    assert ctrl.decision == "u"  # the start i = 0 is singular: the v form's u_0 is undefined there
    res = exp.run(ctrl)
    assert not np.any(res.status == int(StepStatus.FALLBACK)) and res.u[0, 0] > 1.0
    away = Experiment.from_model(MOTOR, scenario="cold_start", duration=0.1, x0={"i": 1.0})
    assert away.make_controller("nmpc-ipopt").decision == "v"  # an explicit input map, a regular start


def test_decision_v_at_the_singular_point_says_to_use_decision_u() -> None:
    exp = Experiment.from_model(MOTOR, scenario="cold_start", duration=0.03)
    ctrl = exp.make_controller("nmpc-ipopt", decision="v")
    assert ctrl.decision == "v"  # asked for: the NLP inlines the input map
    res = exp.run(ctrl)
    failed = [e for e in res.events if e.kind in ("solver_failed", "nonfinite")]
    assert failed and failed[0].step == 0
    msg = failed[0].message
    assert "singular" in msg and "w = 0, i = 0" in msg
    assert "decision='u'" in msg and "nmpc-ipopt.decision=u" in msg
