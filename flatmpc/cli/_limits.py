"""What the command line says about a run's soft limits (simulate, compare).

``soft_limit_note(name, count, n, excess, lo, hi, unit, penalty=None) -> str | None``: the note on a soft limit
exceeded on more than :data:`SOFT_NOTE_SHARE` of the ``n`` samples by more than :data:`SOFT_NOTE_EXCESS` of its
width (``penalty``: the controller's ``soft_penalty`` pair, named in the note; ``flag`` the option that raises
it). The text follows ``note:``.

``offset_note(tracking, plant_differs, system, estimated=False) -> str | None``: a run on a plant that is not the
model whose flat outputs end outside their settling band: the offset of a loop without a disturbance channel for the
difference (``estimated``: or the estimator's loss or bias).
"""

from __future__ import annotations

import math

from flatmpc.limits import limit_scale

__all__ = ["SOFT_NOTE_EXCESS", "SOFT_NOTE_SHARE", "offset_note", "soft_limit_note"]

SOFT_NOTE_SHARE, SOFT_NOTE_EXCESS = 0.1, 1e-3
"""A soft limit is noted when it is exceeded on more than this share of the samples by more than this share of
its width (a satellite's wheel-speed limit: 89 of 120 samples, 4.67 rad/s beyond 600 rad/s, by MPC-DF and NMPC
alike, under the default penalty)."""


def soft_limit_note(name: str, count: int, n: int, excess: float, lo: float, hi: float, unit: str,
                    penalty: object = None, flag: str = "--set soft_penalty=L1,L2",
                    saturated: int = 0, multi: bool = False, takes_soft: bool = True) -> str | None:
    """The note on a soft limit the run exceeds on many samples (:data:`SOFT_NOTE_SHARE`), or None; ``saturated``:
    how many of those samples had every input on a hard limit (:meth:`flatmpc.limits.Limits.saturated_beyond`);
    ``takes_soft`` False: the controller has no soft limits (no penalty to raise: a passive law, a tracking law)."""
    width = limit_scale(lo, hi)  # a one-sided limit: its finite bound's magnitude
    if not (n and count > SOFT_NOTE_SHARE * n and excess > SOFT_NOTE_EXCESS * width):
        return None
    said = (f"the soft limit {name} is exceeded on {count} of {n} samples, by up to {excess:.4g} {unit} "
            f"({100.0 * excess / width:.2g} % of its width)")
    if not takes_soft:
        return (f"{said}; this controller does not take soft limits (it has no penalty to raise): the limit "
                "applies to the predictive controllers.")
    if saturated > 0.5 * count:  # the inputs could not do more there: a larger penalty changes nothing
        on = "every input was on a hard limit" if multi else "the input was on its hard limit"
        return (f"{said}; on {saturated} of those samples {on}, so the actuators cannot "
                "hold it there and a larger penalty does not help: give the limit a margin the actuators can reach, "
                "or more actuator authority.").replace("  ", " ")
    return (f"{said}: its penalty holds it only where the penalty's weight exceeds what the cost gains beyond it; "
            f"raise it{_penalty_now(penalty)} ({flag}, or the scenario's soft_penalty) or give the limit a "
            "margin.").replace("  ", " ")


def _penalty_now(penalty: object) -> str:
    """`` (now l1, l2 per unit of the width)`` for a controller's soft_penalty pair, else ''."""
    try:
        l1, l2 = (float(v) for v in penalty)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        return ""
    return f" (now {l1:g}, {l2:g} per unit of the limit's width)"


def offset_note(tracking: object, plant_differs: bool, system: object, estimated: bool = False) -> str | None:
    """The note on a plant != model run ending off its setpoint (module docstring), or None. ``estimated``: the
    run had an estimator (its own warnings say when it lost or biased the estimate)."""
    if not plant_differs:
        return None
    off = [o for o in getattr(tracking, "outputs", ()) if not math.isfinite(o.settling_time) and math.isfinite(o.final)]
    if not off:
        return None
    said = ", ".join(f"{o.output} {o.final:.4g} {o.unit}".rstrip() for o in off)
    channels = getattr(system, "disturbance_names", ())
    have = f" (the model's disturbances: {', '.join(channels)})" if channels else ""
    if estimated:
        return (f"the run ends off its setpoint ({said}) on a plant that is not the model, under the estimator: "
                "either the estimate is lost or biased (the warnings above say so when they see it), or no "
                f"disturbance channel absorbs that difference{have}. Compare the run without --estimator (the exact "
                "state): an offset there too needs a channel (flatmpc.with_disturbances in the model's build()); one "
                "only here is the estimator's (its tuning, its sensors; docs/estimation.md).")
    return (f"the run ends off its setpoint ({said}) on a plant that is not the model: a loop without a disturbance "
            f"channel for that difference keeps an offset{have}; declare one (flatmpc.with_disturbances in the "
            "model's build(), estimated with --estimator ekf) for an offset-free loop (docs/estimation.md).")
