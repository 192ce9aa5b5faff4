"""Can a reference be held within the limits? ``x_ref``/``u_ref`` checked against the resolved limits.

Call contract
-------------
::

    msgs = reference_limit_warnings(reference, maps, limits, t_end=duration)   # -> list[str]

* The reference is bound to ``maps`` and mapped to ``(x_ref, u_ref)`` (dbar zero, nominal p)
  at its start, at every setpoint step time, and over every planned motion (41 samples each),
  within ``[t_start, t_end]``.
* :func:`check_reference_in_box` refuses (:class:`ReferenceInputError`, a usage error: exit
  code 2 in the CLI) a reference that cannot be bound, or a setpoint whose held values map to a
  state or input outside the verification box (``Signal.range``) where the maps are verified.
* One one-line message per state or input whose reference leaves its limit (the limits object
  of :meth:`flatmpc.scenario.Scenario.resolve_limits`: inputs hard, states soft); the message
  says the largest needed value and when, the limit, from when the reference is outside it (when
  that is earlier), and that the loop saturates instead of holding it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError, FlatMPCError, UnknownOptionError, reraise_interrupt
from flatmpc.flatness.maps import FlatnessMaps

__all__ = ["ReferenceInputError", "check_reference_in_box", "reference_limit_warnings"]


class ReferenceInputError(ConfigurationError):
    """A reference the user gave cannot be tracked by these maps (a usage error: exit code 2)."""

    usage_error = True


def check_reference_in_box(reference: Any, maps: FlatnessMaps, *, defined_only: bool = False) -> None:
    """Bind ``reference`` and check its held setpoint values inside the verification box.

    Raises
    ------
    UnknownOptionError
        The reference names an unknown flat output or misses one.
    ReferenceInputError
        It cannot be bound (e.g. a planned step leaves the box), or a held setpoint value maps
        (v = 0, dbar = 0, nominal p) to a state or input outside its ``Signal.range``; with
        ``defined_only`` only to one the maps have no value for (a singular point of the maps, where
        the input has no effect: no controller can hold it).
    """
    try:
        bound = reference.bind(maps)
    except UnknownOptionError:
        raise
    except FlatMPCError as exc:
        reraise_interrupt(exc)
        raise ReferenceInputError(" ".join(str(exc).split())) from None
    if getattr(bound, "segments", None):  # a planned reference: its planner checked the end points
        return
    ch = getattr(bound, "change_times", None)
    t = np.unique(np.concatenate([[-np.inf], np.asarray(ch if ch is not None else [], dtype=float)]))
    t[0] = t[1] - 1.0 if t.size > 1 else 0.0
    X, U = bound.state_input(t)
    Y = bound.z(t)
    from flatmpc.references.base import output_offsets

    system = maps.system
    for k in range(t.size):
        signals = [*zip(system.states, X[k], strict=True), *zip(system.inputs, U[k], strict=True)]
        for j, (sig, val) in enumerate(signals):
            lo, hi = (float(v) for v in sig.range)
            if defined_only and np.isfinite(val):
                continue
            if not (np.isfinite(val) and lo <= val <= hi):
                ys = ", ".join(f"{n}={Y[k, c]:.6g}" for n, c in zip(system.output_names, output_offsets(maps),
                                                                     strict=True))
                when = "" if k == 0 else f" from t = {t[k]:g} s"
                if not np.isfinite(val) and j < system.nx:  # a state: the inverse state map found none
                    # every state without a value (a block solved together fails together: name them all)
                    none = ", ".join(f"{st.name} in [{float(st.range[0]):g}, {float(st.range[1]):g}] {st.unit}"
                                     for st, xv in zip(system.states, X[k], strict=True) if not np.isfinite(xv))
                    raise ReferenceInputError(
                        f"the setpoint {ys}{when} has no state in the verification box: the inverse state map "
                        f"finds no {none} for it (its state lies beyond the "
                        "box, or at a singular point of the maps), so no controller can hold it. Choose a setpoint "
                        "whose state lies inside the box away from the singular set (flatmpc derive reports it), or "
                        "widen the states' ranges in the model."
                    )
                beyond = [] if np.isfinite(val) else [
                    (st, xv) for st, xv in zip(system.states, X[k], strict=True)
                    if np.isfinite(xv) and not float(st.range[0]) <= xv <= float(st.range[1])]
                if beyond:  # the input map has no value where the state is off the box
                    st, xv = beyond[0]
                    raise ReferenceInputError(
                        f"the setpoint {ys}{when} has no {sig.name}: it maps to {st.name} = {xv:.4g} {st.unit}, "
                        f"outside the verification box [{st.range[0]:g}, {st.range[1]:g}] {st.unit}, where the input "
                        "map has no value. Choose a setpoint whose state lies inside the box, or widen the signal's "
                        "range in the model."
                    )
                if not np.isfinite(val):
                    beside = _input_beside_range(maps, X[k]) if j >= system.nx and np.all(np.isfinite(X[k])) else None
                    if beside is not None:  # an input outside the declared range gives it
                        raise ReferenceInputError(f"the setpoint {ys}{when} has no {sig.name} in its range: {beside}")
                    raise ReferenceInputError(
                        f"the setpoint {ys}{when} has no {sig.name}: the flatness maps have no value there (a "
                        "singular point, where the input does not act on the flat output, or no state at all), so "
                        "no controller can hold it. Choose a setpoint away from it (flatmpc derive reports the "
                        "singular set)."
                    )
                raise ReferenceInputError(
                    f"the setpoint {ys}{when} maps to {sig.name} = {val:.4g} {sig.unit}, outside the verification "
                    f"box [{lo:g}, {hi:g}] {sig.unit} where the flatness maps are verified. Choose a setpoint inside "
                    "it, or widen the signal's range in the model."
                )


def _input_beside_range(maps: FlatnessMaps, x: np.ndarray) -> str | None:
    """At a held setpoint's state x (v = 0, dbar = 0, nominal p), the diagnosis when an input outside the
    declared range holds it (:func:`~flatmpc.flatness.no_input.input_beyond_range`), else None."""
    from flatmpc.flatness.no_input import input_beyond_range

    s = maps.system
    beyond = input_beyond_range(maps, np.asarray(x, dtype=float), np.zeros(s.nu), np.zeros(len(maps.dbar_names)),
                                np.asarray(s.p_default, dtype=float))
    return None if beyond is None else f"{beyond[0]}. {beyond[1]}"


def _times(bound: Any, t_start: float, t_end: float) -> np.ndarray:
    ts = [t_start, t_end]
    ch = getattr(bound, "change_times", None)
    if ch is not None:
        ts.extend(float(t) for t in ch)
    for a, T in getattr(bound, "segments", None) or ():
        ts.extend(np.linspace(float(a), float(a) + float(T), 41).tolist())
        ts.append(float(a) + float(T) + 1e-9)
    t = np.unique(np.asarray(ts, dtype=float))
    if getattr(bound, "after", None) == "end":  # a plan that ends is not read outside its motions
        t = t[(t >= bound.t_start) & (t <= bound.t_end)]
    return t[(t >= t_start) & (t <= t_end)]


def reference_limit_warnings(
    reference: Any, maps: FlatnessMaps, limits: Any, *, t_start: float = 0.0, t_end: float = np.inf,
) -> list[str]:
    """Messages for every limit the reference's x_ref / u_ref leaves (module docstring).

    Parameters
    ----------
    reference : Reference or None
        What the controllers track (None: nothing to check).
    maps : FlatnessMaps
        The system's maps.
    limits : Limits
        Resolved limits (``u_lo``, ``u_hi``, ``x_lo``, ``x_hi`` arrays, -inf/inf without a bound).
    t_start, t_end : float
        The simulated window [s].
    """
    if reference is None or maps is None:
        return []
    bound = reference.bind(maps)
    t = _times(bound, float(t_start), float(min(t_end, 1e12)))
    if t.size == 0:
        return []
    X, U = bound.state_input(t)
    Y = bound.z(t)
    from flatmpc.references.base import output_offsets

    cols = output_offsets(maps)
    system = maps.system
    out = []
    checks = [("input", system.inputs, U, limits.u_lo, limits.u_hi),
              ("state", system.states, X, limits.x_lo, limits.x_hi)]
    qidx = tuple(getattr(limits, "quantity_index", ()))
    if qidx:  # limited quantities at (x_ref, u_ref, d = 0), e.g. a suspension travel a ride height needs
        from flatmpc.references.plan_limits import quantities_along

        Qv = quantities_along(system, X, U, np.zeros(maps.n_dbar), system.p_default)[:, list(qidx)]
        checks.append(("quantity", [system.quantities[j] for j in qidx], Qv,
                       np.asarray(limits.q_lo, dtype=float), np.asarray(limits.q_hi, dtype=float)))
    for kind, sigs, vals, lo, hi in checks:
        for i, sig in enumerate(sigs):
            exc = np.maximum(vals[:, i] - hi[i], lo[i] - vals[:, i])
            bad = ~np.isfinite(vals[:, i]) | (exc > 1e-9 * max(1.0, float(np.nanmax(np.abs(vals[:, i]), initial=0))))
            if not bad.any():
                continue
            k = int(np.argmax(np.where(np.isfinite(exc), exc, np.inf)))  # the worst sample
            first = int(np.argmax(bad))  # the worst need can come after the reference first leaves the limit
            since = f" (outside it from t = {t[first]:.4g} s)" if t[first] < t[k] else ""
            at = ", ".join(f"{n}={Y[k, c]:.6g}" for n, c in zip(system.output_names, cols, strict=True))
            hard = "the input saturates" if kind == "input" else "the soft limit is violated"
            out.append(
                f"the reference needs {kind} {sig.name} = {vals[k, i]:.4g} {sig.unit} at t = {t[k]:.4g} s ({at}), "
                f"outside its limit [{lo[i]:g}, {hi[i]:g}] {sig.unit}{since}: {hard} and the reference cannot be "
                "held; choose a reachable setpoint or widen the limit (--limit)."
            )
    return out
