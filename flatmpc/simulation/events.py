"""The closed loop's own events: which kinds are warnings, the step-0 checks, the summary before a divergence.

Call contract
-------------
* :data:`WARNING_EVENTS`: the event kinds the command line prints as warnings.
* ``_startup_events(system, controller, options) -> list[ControllerEvent]``: the loop's events at
  step 0: ``"hold_mismatch"`` (the controller predicts with another input hold than the plant's)
  and ``"unverified_maps"`` (its flatness maps failed their verification); empty when neither.
* ``_integrator_events(system, options, Ts, x0, p)``: ``"unstable_integrator"`` at step 0 when the
  plant's RK4 at ``options.substeps`` lets a decaying mode of df/dx grow on the box or at x0
  (:mod:`flatmpc.stiffness`: a slider's tanh friction at rest), with the substeps that hold it.
* ``_events_before(controller, sim_events) -> str``: the events reported so far (the
  controller's and the loop's, warnings left out) as counts by kind and the last one, for a
  divergence message; ``""`` without any.
* ``_SINGULAR_HINT``: what to do when the inner loop's input map gives a non-finite u.
"""

from __future__ import annotations

import numpy as np

from flatmpc.controllers.base import Controller, ControllerEvent
from flatmpc.simulation.options import SimulationOptions
from flatmpc.system import FlatSystem

WARNING_EVENTS = ("reference_limits", "reference_unweighted", "hold_mismatch", "unverified_maps",
                  "unstable_integrator")
"""Event kinds the command line prints as warnings: a reference outside the limits, or one the controller's cost
does not weigh (Experiment), a controller that predicts with another input hold than the plant's
(``hold_mismatch``, step 0), a controller built on flatness maps that failed their verification
(``unverified_maps``, step 0), and a plant whose RK4 substeps are too long for its stiffest decaying mode
(``unstable_integrator``, step 0)."""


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


def _integrator_events(system: FlatSystem, options: SimulationOptions, Ts: float, x0: np.ndarray,
                       p: np.ndarray) -> list[ControllerEvent]:
    """The plant's RK4 unstable on the box or at x0 (module docstring): one step-0 event, or none."""
    if options.integrator != "rk4":
        return []
    from flatmpc.stiffness import box_mode, stable_substeps

    try:
        mode = box_mode(system, p, [x0])
    except (RuntimeError, ValueError, np.linalg.LinAlgError):  # a Jacobian CasADi cannot evaluate: nothing to say
        return []
    h = Ts / options.substeps
    growth = mode.growth(h)
    if not growth > 1.0 + 1e-9:
        return []
    need = stable_substeps(mode, Ts, options.substeps)
    lam, where = mode.fastest_growing(h)
    at = ", ".join(f"{n} = {v:.4g}" for n, v in zip(system.state_names, where.tolist(), strict=True))
    if abs(lam.imag) <= 1e-9 * abs(lam):
        bound = f"h lambda = {h * lam.real:.3g}, RK4 keeps a decaying mode decaying for h lambda down to -2.79"
    else:
        bound = (f"h lambda = {_eigenvalue(h * lam, 3)}, RK4 keeps a lightly damped oscillation decaying only "
                 "while |h Im lambda| stays below about 2.83")
    return [ControllerEvent(0, 0.0, "unstable_integrator", (
        f"the plant's RK4 ({options.substeps} substeps of {h:.3g} s) is unstable for a mode of the box: df/dx has "
        f"the eigenvalue {_eigenvalue(lam)} 1/s at {at} ({bound}), so rounding grows {growth:.3g} times per "
        f"substep there and the simulated plant is not the model's. Run with --substeps {need} (flatmpc simulate, "
        f"flatmpc compare; SimulationOptions(substeps={need}) in Python) or --integrator cvodes."))]


def _eigenvalue(lam: complex, digits: int = 4) -> str:
    """An eigenvalue as text: its real part alone when it is real."""
    if abs(lam.imag) <= 1e-9 * abs(lam):
        return f"{lam.real:.{digits}g}"
    return f"{lam.real:.{digits}g}{lam.imag:+.{digits}g}j"


_SINGULAR_HINT = ("The flatness input map is not defined there (a singular decoupling matrix or a non-finite "
                  "value): start away from the singular set (flatmpc derive reports it), limit the states away from "
                  "it, or choose another flat output.")
