"""The fallback-share warning's hint for an NMPC whose IPOPT met a NaN (the v decision's input map without a u)."""

from __future__ import annotations

from flatmpc.controllers.base import ControllerEvent
from flatmpc.controllers.registry import fallback_warning


def _events(solver_message: str) -> list[ControllerEvent]:
    ev = []
    for k in range(110, 140):
        ev.append(ControllerEvent(k, 5.0 * k, "solver_failed", solver_message))
        ev.append(ControllerEvent(k, 5.0 * k, "fallback", "applied the previous plan's next input"))
    return ev


def test_a_nan_in_ipopt_points_to_the_u_decision() -> None:
    text = fallback_warning("nmpc-ipopt", _events("ipopt returned 'Invalid_Number_Detected'"), 100)
    assert text is not None and "--set nmpc-ipopt.decision=u" in text


def test_other_failures_and_other_controllers_get_no_such_hint() -> None:
    assert "decision=u" not in (fallback_warning("nmpc-ipopt", _events("ipopt returned 'Maximum_Iterations_Exceeded'"),
                                                 100) or "x")
    assert "decision=u" not in (fallback_warning("mpc-df", _events("ipopt returned 'Invalid_Number_Detected'"), 100)
                                or "x")
