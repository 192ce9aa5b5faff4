"""What the command line says about a run's estimator (simulate, compare): its sensors, its tuning, its loss.

Call contract
-------------
* ``check_sensor_choice(model, sensors)`` before any work: ``--sensors`` (``{name: density or None}``) on a
  model that declares no sensors raises a ConfigurationError marked as a usage error (exit 2).
* ``estimator_bandwidth_warning(system, metadata, Ts) -> str | None``: a disturbance chain at its default
  intensity tuned to a bandwidth [Hz] above the sensors' Nyquist frequency (``metadata`` is a
  SimulationResult's: its ``estimator`` and ``sensors`` entries; Ts [s] the control period).
* ``estimate_warning(result, system=None) -> str | None``: the first step whose estimate is beyond a declared
  range by more than the range's width, or not finite (``result.estimate.s`` (n_steps, n_s), ``.P``
  (n_steps, n_s, n_s), ``result.t`` (n_steps + 1,) [s]).
* ``inconsistency_warning(metrics, system, kind, unobservable=()) -> str | None``: an estimate whose state errors
  lie within 3 sigma of its own covariance on fewer than :data:`CONSISTENT_SHARE` of the samples (a consistent filter:
  99.7 %): biased by a plant that differs from the model beyond the process noise, or (``unobservable``, the run's
  ``estimator_unobservable``) not seen by the sensors (the states only: a disturbance channel that absorbs that
  difference has no truth to compare with).

* ``unobservable_note(unobservable, said="") -> str | None``: the directions the sensors do not observe
  (``estimator_unobservable``) that ``said`` (the inconsistency warning) does not already name.
* ``estimation_warnings(result, metrics, system, name=None) -> list[str]``: the lines (``warning: ...``,
  ``note: ...``) simulate and compare print for a run with an estimator: a lost estimate, an inconsistent one
  (both when both hold), what the sensors do not observe.

Each ``*_warning`` / ``*_note`` returns the text after ``warning:`` / ``note:``; the caller prints it.
"""

from __future__ import annotations

import math

__all__ = ["CONSISTENT_SHARE", "check_sensor_choice", "estimate_warning", "estimation_warnings",
           "estimator_bandwidth_warning", "inconsistency_warning", "unobservable_note"]

CONSISTENT_SHARE = 0.5
"""The least share of samples a state's estimate error lies within 3 sigma on before the run is warned of (a
consistent filter: 99.7 %; a motor whose resistance and flux were 40 % and 10 % off the model: 6.4 %, its
measured speed estimated 2.2 % off)."""


def inconsistency_warning(metrics: object, system: object, kind: str,
                          unobservable: list[dict[str, float]] | tuple = ()) -> str | None:
    """The warning for an estimate inconsistent with its own covariance (module docstring), or None.

    ``unobservable``: the directions of the estimate the sensors do not observe (a run's metadata
    ``estimator_unobservable``, :func:`flatmpc.estimation.observability.unobservable_directions`); a low share on
    a state in one of them is said to be that, not a model error."""
    from flatmpc.estimation.observability import direction_text

    shares = getattr(metrics, "within_3sigma", {})
    states = [n for n in getattr(system, "state_names", ()) if n in shares and math.isfinite(shares[n])]
    low = [n for n in states if shares[n] < CONSISTENT_SHARE]
    if not low:
        return None
    def holds(d: dict[str, float], n: str) -> bool:  # the state n has a part in the direction d
        return abs(d.get(n, 0.0)) >= 0.1

    dirs = [d for d in unobservable if any(holds(d, n) for n in low)]
    blind = [n for n in low if any(holds(d, n) for d in dirs)]
    biased = [n for n in low if n not in blind]
    nees = float(getattr(metrics, "nees", math.nan))
    parts = []
    if blind:
        parts.append(
            f"{_unobserved([direction_text(d) for d in dirs])}: it drifts with the process noise, and the error of "
            f"{', '.join(blind)} lies within 3 sigma on {', '.join(f'{100.0 * shares[n]:.1f} %' for n in blind)} of "
            f"the samples. {_ADD_SENSOR}")
    if biased:
        said = ", ".join(f"{n} on {100.0 * shares[n]:.1f} %" for n in biased)
        parts.append(
            f"the error lies within 3 sigma for {said} of the samples (a consistent filter: 99.7 %; NEES/nx = "
            f"{nees:.3g}, 1 when consistent). The plant differs from the model beyond the process noise and the "
            "estimate is biased: declare the unmodelled effect as a disturbance channel (with_disturbances in the "
            "model's build()) or raise the process noise (flatmpc.estimation.EstimatorOptions; docs/estimation.md)")
    return f"the {kind}'s estimate is inconsistent with its own covariance: " + "; and ".join(parts) + "."


def check_sensor_choice(model: str, sensors: dict[str, float | None] | None) -> None:
    """``--sensors`` chooses among the sensors a model declares: a model that declares none is refused here,
    with the declaration to write (a ConfigurationError, exit 2), instead of the estimator's "none were given"."""
    if sensors is None:
        return
    import flatmpc
    from flatmpc.errors import ConfigurationError

    system = flatmpc.load_model(model).system
    if system.sensors is not None:
        return
    example = ", ".join(f"Sensor({n!r}, {d if d is not None else 'NOISE_DENSITY'})" for n, d in sensors.items())
    err = ConfigurationError(
        f"--sensors chooses among the sensors a model declares, and {system.name!r} declares none; declare them "
        f"in the model file, FlatSystem(..., sensors=[{example}]) (flatmpc.sensors.Sensor: a state, input, "
        "disturbance or quantity by name, its noise density [unit/sqrt(Hz)]).")
    err.usage_error = True  # type: ignore[attr-defined]
    raise err


def check_sensor_rate(model: str, scenario: str | None, command: str | None, ts: float | None,
                      rate: float | None) -> None:
    """``--sensor-rate`` must be the control rate 1/Ts divided by a whole number: refused here, before any work,
    as a usage error naming the flag (exit 2), instead of the estimator's ``SensorSet.rate`` error (exit 1) after
    the maps were derived. Ts is ``--ts`` or the chosen scenario's; without either nothing is checked here."""
    if rate is None:
        return
    import flatmpc

    if ts is None:
        sc = flatmpc.load_model(model).select_scenario(scenario, command)
        if sc is None:
            return
        ts = float(sc.Ts)
    m = 1.0 / (float(rate) * float(ts))
    mi = round(m)
    if mi < 1 or abs(m - mi) > 1e-9 * max(1.0, m):
        from flatmpc.cli._args import UsageError

        near = sorted({max(int(m), 1), max(int(m) + 1, 1)})
        raise UsageError(
            f"--sensor-rate {rate:g} Hz: expected the control rate {1.0 / ts:g} Hz (Ts = {ts:g} s) divided by a whole "
            f"number (a measurement every m control steps), received {m:.6g} steps per measurement; give e.g. "
            + " or ".join(f"--sensor-rate {1.0 / (k * ts):.6g}" for k in near) + ".")


def estimator_bandwidth_warning(system: object, metadata: dict[str, object], Ts: float) -> str | None:
    """The warning for an estimator whose disturbance chains follow signals faster than its sensors can see.

    A chain driven at the default intensity is tuned to a ``bandwidth`` [Hz] (``DisturbanceModel``; unless
    given, 10 Hz at most a tenth of the sensors' rate, ``default_bandwidth``); above the sensors' Nyquist
    frequency (half their sample rate: the result's ``sensors`` rate, else 1 / Ts) the filter lets the
    disturbance and its derivatives move faster than any measurement can tell, and the controllers act on
    that noise. None when every chain is within it (or there is no estimator).
    """
    from flatmpc.estimation.options import default_bandwidth

    est = metadata.get("estimator")
    if not isinstance(est, dict):
        return None
    sensors = metadata.get("sensors")
    rate = sensors.get("rate") if isinstance(sensors, dict) else None
    rate = float(rate) if isinstance(rate, (int, float)) and rate > 0 else 1.0 / float(Ts)
    nyquist = 0.5 * rate
    given = est.get("disturbances") or {}
    fast = []
    for sig in getattr(system, "disturbances", ()):
        dm = given.get(sig.name) if isinstance(given, dict) else None
        if dm is None:
            kind, bw, inten = ("constant" if sig.constant else "chain"), default_bandwidth(rate), None
        else:
            kind, bw, inten = dm.get("kind"), dm.get("bandwidth"), dm.get("intensity")
            bw = default_bandwidth(rate) if bw is None else bw
        if kind == "chain" and inten is None and isinstance(bw, (int, float)) and bw > nyquist:
            fast.append((sig.name, float(bw)))
    if not fast:
        return None
    names = ", ".join(f"{n} ({bw:g} Hz)" for n, bw in fast)
    first = fast[0][0]
    return (f"the {est.get('kind', 'estimator')}'s disturbance chains follow signals faster than the sensors' "
            f"Nyquist frequency {nyquist:g} Hz: {names}; their estimates (and derivatives, which MPC-DF and DF-FF "
            "read) then move with the measurement noise. Give the model's scenario estimator=EstimatorOptions("
            f"kind=..., disturbances={{{first!r}: DisturbanceModel('chain', bandwidth=...)}}) below {nyquist:g} Hz, "
            f"or {first!r}: 'constant' (flatmpc.estimation; docs/estimation.md).")


def estimate_warning(result: object, system: object = None) -> str | None:
    """The warning for a run whose estimator lost its estimate, or None (no estimator, or nothing lost).

    Lost: an entry that is not finite (with the first step whose covariance P had a negative eigenvalue before
    it), or, with ``system``, a state or disturbance estimate beyond its declared range by more than the range's
    width (the box the flatness maps are verified in).
    """
    import numpy as np

    est = getattr(result, "estimate", None)
    if est is None:
        return None
    s = np.asarray(est.s, dtype=float)
    if s.ndim != 2 or not s.size:
        return None
    t = np.asarray(getattr(result, "t", []), dtype=float)

    def at(j: int) -> str:
        return f"step {j} (t = {t[j]:g} s)" if j < t.size else f"step {j}"

    tail = ("the controllers read it from there, so what fails after it (fallbacks, a non-finite input) follows "
            "from the estimator. Check its disturbance models and tuning (flatmpc.estimation.EstimatorOptions; "
            "docs/estimation.md).")
    bad = np.flatnonzero(~np.all(np.isfinite(s), axis=1))
    first_nan = int(bad[0]) if bad.size else s.shape[0]
    ranges = {}
    for sig in (*getattr(system, "states", ()), *getattr(system, "disturbances", ())):
        ranges[sig.name] = (sig.range, sig.unit)
    first_out, out_text = s.shape[0], ""
    for i, name in enumerate(est.names):
        if name not in ranges or i >= s.shape[1]:
            continue
        (lo, hi), unit = ranges[name]
        width = hi - lo
        if not (math.isfinite(lo) and math.isfinite(hi) and width > 0):
            continue
        with np.errstate(invalid="ignore"):
            far = np.flatnonzero((s[:first_nan, i] < lo - width) | (s[:first_nan, i] > hi + width))
        if far.size and int(far[0]) < first_out:
            first_out = int(far[0])
            out_text = (f"its estimate of {name} left its declared range [{lo:g}, {hi:g}] {unit} by more than "
                        f"the range's width at {at(first_out)} ({s[first_out, i]:.4g} {unit})").replace("  ", " ")
    if first_out < s.shape[0]:
        return (f"the {est.kind}'s estimate left the box the maps are verified in: {out_text}; the controllers act "
                "on it from there. Check its disturbance models and tuning (flatmpc.estimation.EstimatorOptions; "
                "docs/estimation.md).")
    if not bad.size:
        return None
    names = [n for n, v in zip(est.names, s[first_nan], strict=False) if not np.isfinite(v)]
    lost = ""
    P = np.asarray(getattr(est, "P", np.zeros((0, 0, 0))), dtype=float)
    if P.ndim == 3 and P.shape[0] >= first_nan > 0:
        for j in range(first_nan):
            Pj = 0.5 * (P[j] + P[j].T)
            if np.all(np.isfinite(Pj)) and np.linalg.eigvalsh(Pj)[0] < -1e-9 * max(1.0, float(np.max(np.abs(Pj)))):
                lost = f"; its covariance P had a negative eigenvalue from {at(j)}"
                break
    return (f"the {est.kind}'s estimate is not finite from {at(first_nan)} on ({', '.join(names)}){lost}: " + tail)


def unobservable_note(unobservable: list[dict[str, float]] | tuple = (), said: str = "") -> str | None:
    """The note on the directions of the estimate the sensors do not observe (module docstring), or None: none, or
    each already named in ``said`` (the inconsistency warning's text)."""
    from flatmpc.estimation.observability import direction_text

    rest = [t for t in (direction_text(d) for d in unobservable) if t not in said]
    if not rest:
        return None
    return (f"{_unobserved(rest)}: the estimate there drifts with the process noise, and so does what the "
            f"controller does with it. {_ADD_SENSOR}.")


_ADD_SENSOR = ("Add a sensor that sees it (flatmpc.sensors.Sensor in the model's sensors, then --sensors) or keep it "
               "out of the controller's cost")


def _unobserved(texts: list[str]) -> str:
    """``the sensors do not observe a + b (...)``: the directions as combinations, and what that means."""
    return (f"the sensors do not observe {', '.join(texts)} (no measurement moves the estimate along "
            f"{'these directions' if len(texts) > 1 else 'this direction'}, in the model linearized at the run's "
            "estimates)")


def estimation_warnings(result: object, metrics: object, system: object, name: str | None = None) -> list[str]:
    """The lines a command prints for a run with an estimator (module docstring)."""
    who = f"{name}: " if name else ""
    kind = getattr(getattr(result, "estimate", None), "kind", "estimator")
    unobs = (getattr(result, "metadata", None) or {}).get("estimator_unobservable", ())
    lines = []
    if (lost := estimate_warning(result, system)) is not None:
        lines.append(f"warning: {who}{lost}")
    off = inconsistency_warning(metrics, system, kind, unobs) if metrics is not None else None
    if off is not None:
        lines.append(f"warning: {who}{off}")
    if (blind := unobservable_note(unobs, off or "")) is not None:
        lines.append(f"note: {who}{blind}")
    return lines
