"""An end point on a limit up to rounding is on it: planning from rest on a limit is not refused.

A tank fed through an inline heater (pump flow F a first-order lag of the command up; tank
temperature T heated by the inflow at the heater outlet Th): at rest at ambient, Th = T = Ta,
the heater outlet's lower limit. The maps give Th 6e-14 K below it one step off the pump-off
state, which the planners refused as "outside its limit [293.15, 368]"; pump off itself is a
singular point of the maps (the flow multiplies Th), named as such instead of the pump command's
-8e-16 V "outside the verification box [0, 12]". A real violation, 1e-5 K below the limit, is
still refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc import FlatSystem
from flatmpc.errors import SingularityError
from flatmpc.flatness import derive_flatness
from flatmpc.model_loader import load_model
from flatmpc.references import PlanInfeasibleError, plan_optimal, plan_point_to_point

TA = 293.15


def _tank() -> FlatSystem:
    return load_model(str(Path(__file__).with_name("natural_models") / "flow_heater.py")).system


@pytest.fixture(scope="module")
def maps():
    return derive_flatness(_tank())


def test_a_start_on_a_limit_up_to_rounding_plans(maps) -> None:
    # the inputs step at the ends (as plan_minimum_time's default): the heater's outlet leaves ambient at once
    plan = plan_optimal(maps, {"flow": 0.001, "temp": TA}, {"flow": 0.3, "temp": 333.15}, 400.0,
                        free_end_inputs=True)
    assert plan.check() == []
    assert plan.report is not None and plan.report.T == 400.0


def test_a_real_violation_of_the_limit_is_still_refused(maps) -> None:
    # 1e-6 K below ambient at rest needs Th 1.3e-5 K below its limit: far above rounding, refused
    with pytest.raises(PlanInfeasibleError, match=r"plan_optimal: the start point itself has Th = 293\.1499") as e:
        plan_optimal(maps, {"flow": 0.001, "temp": TA - 1e-6}, {"flow": 0.3, "temp": 333.15}, 400.0)
    assert e.value.limit == "Th"
    assert "by 1.3e-05 K" in str(e.value)  # 1e-6 K (1 + UA / (F cp))


def test_pump_off_is_named_a_singular_point_not_a_rounding_excess(maps) -> None:
    with pytest.raises(SingularityError, match=r"plan_point_to_point: the start state .* singular point") as e:
        plan_point_to_point(maps, {"flow": 0.0, "temp": TA}, {"flow": 0.3, "temp": 333.15}, 300.0)
    assert "verification box" not in str(e.value)


def test_within_bound_takes_rounding_relative_to_the_width() -> None:
    from flatmpc.references.endpoints import END_ROUNDING_TOL, within_bound

    width = 368.0 - TA
    assert within_bound(TA - 0.5 * END_ROUNDING_TOL * width, TA, 368.0)
    assert not within_bound(TA - 2.0 * END_ROUNDING_TOL * width, TA, 368.0)
    assert within_bound(-8.3e-16, 0.0, 12.0) and not within_bound(-1e-6, 0.0, 12.0)
    assert within_bound(5.0 + 1e-9, -np.inf, 5.0) and not within_bound(5.0 + 1e-7, -np.inf, 5.0)  # one-sided: |5|
    assert not within_bound(float("nan"), 0.0, 1.0)


def test_a_planned_signal_on_its_limit_up_to_rounding_is_no_violation():
    """A valve closed at rest maps to u = -1.8e-15 on [0, 1]: on the limit; 1e-6 beyond is a violation."""
    import numpy as np

    from flatmpc.model_loader import load_model
    from flatmpc.references.plan_limits import violations

    s = load_model("quarter_car").system
    times = np.linspace(0.0, 1.0, 5)
    X = np.zeros((5, s.nx))
    Q = np.zeros((5, len(s.quantities)))
    layers = [("limit", {"FA": (0.0, 1.0)})]
    U = np.array([[-1.8e-15], [0.5], [1.0], [0.2], [0.0]])
    assert violations(s, times, X, U, Q, layers) == []
    U[3, 0] = 1.0 + 1e-6
    (v,) = violations(s, times, X, U, Q, layers)
    assert v.signal == "FA" and v.t_first == 0.75
