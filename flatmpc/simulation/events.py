"""The closed loop's own events: which kinds are warnings, the step-0 checks, the summary before a divergence.

Call contract
-------------
* :data:`WARNING_EVENTS`: the event kinds the command line prints as warnings.
* ``_startup_events(system, controller, options) -> list[ControllerEvent]``: the loop's events at
  step 0: ``"hold_mismatch"`` (the controller predicts with another input hold than the plant's)
  and ``"unverified_maps"`` (its flatness maps failed their verification); empty when neither.
* ``_events_before(controller, sim_events) -> str``: the events reported so far (the
  controller's and the loop's, warnings left out) as counts by kind and the last one, for a
  divergence message; ``""`` without any.
* ``_SINGULAR_HINT``: what to do when the inner loop's input map gives a non-finite u.
"""

from __future__ import annotations

from flatmpc.controllers.base import Controller, ControllerEvent
from flatmpc.simulation.options import SimulationOptions
from flatmpc.system import FlatSystem

WARNING_EVENTS = ("reference_limits", "hold_mismatch", "unverified_maps")
"""Event kinds the command line prints as warnings: a reference outside the limits (Experiment), a
controller that predicts with another input hold than the plant's (``hold_mismatch``, step 0), and a
controller built on flatness maps that failed their verification (``unverified_maps``, step 0)."""


def _events_before(controller: Controller, sim_events: list[ControllerEvent]) -> str:
    """What the controller (and the loop) reported so far: counts by kind and the last event, or ''."""
    own = getattr(controller, "events", None)
    events = [*(own if isinstance(own, list) else []), *sim_events]
    events = [e for e in events if isinstance(e, ControllerEvent) and e.kind not in WARNING_EVENTS]
    if not events:
        return ""
    counts: dict[str, int] = {}
    for e in events:
        counts[e.kind] = counts.get(e.kind, 0) + 1
    last = max(events, key=lambda e: e.step)
    text = " ".join(last.message.split())
    text = text if len(text) <= 200 else text[:197] + "..."
    kinds = ", ".join(f"{n} {kind}" for kind, n in sorted(counts.items(), key=lambda kv: -kv[1]))
    return f"the controller reported {kinds} event(s), the last at step {last.step} ({last.kind}: {text})"


def _startup_events(system: FlatSystem, controller: Controller, options: SimulationOptions) -> list[ControllerEvent]:
    """The loop's step-0 events: a prediction hold that is not the plant's, maps that failed verification."""
    sim_events: list[ControllerEvent] = []
    held = getattr(controller, "prediction_hold", None)  # "v" / "u": what a flat MPC predicts with
    if held is not None and held != ("u" if options.input_hold == "zoh" else "v"):
        sim_events.append(ControllerEvent(0, 0.0, "hold_mismatch", (
            f"{controller.name} predicts with {held} held over each sample (prediction_hold={held!r}), but the plant "
            f"runs input_hold={options.input_hold!r}, which holds {'u' if options.input_hold == 'zoh' else 'v'}: its "
            f"prediction is not the plant's. Build it with prediction_hold={'u' if held == 'v' else 'v'!r} (the "
            "factories choose it from the scenario's input_hold).")))
    ver = getattr(getattr(controller, "maps", None), "verification", None)
    if ver is not None and not getattr(ver, "passed", True):
        sim_events.append(ControllerEvent(0, 0.0, "unverified_maps", (
            f"{controller.name} runs on flatness maps of {system.name!r} that failed their verification: "
            f"{ver.message}. Its inputs may be wrong where the maps fail; shrink the box to where the system operates "
            "(Signal.range or derive_flatness(box=...)) and derive again.")))
    return sim_events


_SINGULAR_HINT = ("The flatness input map is not defined there (a singular decoupling matrix or a non-finite "
                  "value): start away from the singular set (flatmpc derive reports it), limit the states away from "
                  "it, or choose another flat output.")
