"""Tracking metrics of a closed-loop run against a reference: error peak, RMS, settling time, cost.

Call contract
-------------
::

    tm = tracking_metrics(result, reference, maps, band=0.02)          # -> TrackingMetrics
    print(tracking_table([("MPC-DF", tm1), ("NMPC", tm2)]))
    J = tracking_cost(result, reference, maps, Q, R)                     # -> float

* The flat outputs y_k are read from the logged states, ``y = to_flat(x_k, dbar_k)`` (its
  first entry per output), dbar_k from the logged disturbance; the reference is evaluated at the
  same samples t_k (``reference`` is a :mod:`flatmpc.references` object, bound here).
* Error ``e_k = y_k - y_ref(t_k)``; peak ``max |e_k|`` and RMS ``sqrt(mean e_k^2)`` over
  t_k >= skip, k = 0..N.
* Settling time of each output: measured from ``since`` (default: that output's own last
  reference change, i.e. the last step of its setpoint or the start of the last planned motion
  that moves it; t_0 when its reference is constant) to the first sample after which
  ``|e_k| <= band_i`` for every later sample, with band_i = ``band * |step_i|`` (step_i the
  change of y_ref,i at ``since``, or ``y_ref,i - y_i(t_0)`` for a constant reference) or
  ``band_abs[name]`` in the output's unit. Without a step (the run starts on a constant
  reference, or the step is within 1024 float spacings of the output's magnitude, i.e. rounding:
  a setpoint typed as 0.0032 * 590 against the value computed from x0) the scale is the output's
  verification range width (when it is a state), else ``|y_ref,i|``. ``inf`` when the run ends
  outside the band (the table says "not settled" with the final error).
* ``tracking_cost`` is the stage cost MPC-DF and NMPC minimise with a reference,
  ``J = sum_{k=0}^{N-1} (x_k - x_ref,k)' Q (x_k - x_ref,k) + (v_k - v_ref,k)' R (v_k - v_ref,k)
  + q_k' W q_k`` with ``x_ref,k = from_flat(z_ref(t_k), dbar_k)`` and v_ref at t_k (weighted
  quantities are absolute, as in the controllers).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.metrics.core import _weight_matrix
from flatmpc.references.base import BoundReference, output_offsets

# a step within this many float spacings of the output's magnitude is rounding's, not a step
_ROUNDING_STEPS = 1024

__all__ = ["TrackingMetrics", "TrackingStats", "tracking_cost", "tracking_errors", "tracking_metrics",
           "tracking_table"]


@dataclass(frozen=True)
class TrackingStats:
    """Tracking error of one flat output.

    Attributes
    ----------
    output, unit : str
        Flat output name and unit.
    peak, rms : float
        ``max |e|`` and ``sqrt(mean e^2)`` [unit].
    final : float
        The error at the last sample [unit].
    band : float
        The settling band [unit].
    settling_time : float
        [s] from ``since`` into the band for good; inf when not settled by the end.
    since : float
        Start of the settling measurement [s].
    """

    output: str
    unit: str
    peak: float
    rms: float
    final: float
    band: float
    settling_time: float
    since: float


@dataclass(frozen=True)
class TrackingMetrics:
    """Tracking statistics of every flat output of one run (:func:`tracking_metrics`)."""

    controller: str
    outputs: tuple[TrackingStats, ...]

    def output(self, name: str) -> TrackingStats:
        """The statistics of one flat output (UnknownOptionError for an unknown name)."""
        for s in self.outputs:
            if s.output == name:
                return s
        raise UnknownOptionError("flat output", name, [s.output for s in self.outputs])

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-ready: inf/NaN as strings)."""
        def num(v: float) -> float | str:
            return v if math.isfinite(v) else str(v)

        return {"controller": self.controller, "outputs": [
            {"output": s.output, "unit": s.unit, "peak": s.peak, "rms": s.rms, "final": s.final,
             "band": num(s.band), "settling_time": num(s.settling_time), "since": s.since} for s in self.outputs]}


def _bind(reference: Any, maps: FlatnessMaps) -> BoundReference:
    if not callable(getattr(reference, "bind", None)):
        raise ConfigurationError(
            f"tracking metrics: expected a reference (flatmpc.references.Setpoint, a FlatTrajectory), received "
            f"{type(reference).__name__}."
        )
    return reference.bind(maps)


def _dbar(result: Any, maps: FlatnessMaps) -> np.ndarray:
    """dbar at every sample (N+1, n_dbar) from the logged d and derivatives."""
    n = np.asarray(result.x).shape[0]
    orders = maps.n_dbar_orders
    if orders == 0:
        return np.zeros((n, 0))
    d = np.asarray(result.d, dtype=float)
    if d.shape[1] < orders:
        # the result logs d, d', d'': higher orders by central differences of the last logged one over t
        # (second order in Ts; zero for a constant disturbance, exact for one quadratic in t)
        t = np.asarray(result.t, dtype=float)
        if t.size < 2:
            raise DimensionError(
                f"tracking metrics: the maps need {orders} derivative orders of d, the result logs {d.shape[1]} "
                f"and has {t.size} sample(s) to difference; simulate at least one step."
            )
        extra = [d[:, -1, :]]
        for _ in range(orders - d.shape[1]):
            extra.append(np.gradient(extra[-1], t, axis=0))
        d = np.concatenate([d, np.stack(extra[1:], axis=1)], axis=1)
    return d[:, :orders, :].reshape(n, -1)


def tracking_errors(result: Any, reference: Any, maps: FlatnessMaps) -> tuple[np.ndarray, np.ndarray]:
    """(y, y_ref) at the samples t_k, each of shape (N+1, nu), in the outputs' units."""
    if tuple(result.state_names) != tuple(maps.system.state_names):
        raise ConfigurationError(
            f"tracking metrics: the result is of a system with states {tuple(result.state_names)}, the maps of "
            f"{maps.system.name!r} ({', '.join(maps.system.state_names)}). Use the maps of the simulated system."
        )
    bound = _bind(reference, maps)
    x = np.asarray(result.x, dtype=float)
    t = np.asarray(result.t, dtype=float)
    n = x.shape[0]
    D = _dbar(result, maps)
    p = maps.system.p_default
    tf = maps.to_flat.map(n)
    Z = np.array(tf(x.T, D.T, np.tile(p[:, None], (1, n))), dtype=float).reshape(-1, n).T
    cols = output_offsets(maps)
    return Z[:, cols], bound.z(t)[:, cols]


def _output_changes(bound: BoundReference, cols: Sequence[int], t0: float, t_end: float = math.inf) -> np.ndarray:
    """The time each flat output's reference last changes in [t0, t_end] [s] (t0 for one that never does).

    A setpoint step counts for the outputs whose value differs across it; a planned motion
    (t0..t0+T, the whole motion, not one of its polynomial pieces) for the outputs that move in it (its
    start time is the change). Changes
    after ``t_end`` (the end of the run) are not part of the run and do not count.
    """
    last = np.full(len(cols), float(t0))
    for tc in getattr(bound, "change_times", None) if getattr(bound, "change_times", None) is not None else ():
        if float(tc) > t_end:
            continue
        eps = 1e-9 * max(1.0, abs(float(tc)))
        zz = bound.z(np.array([float(tc) - eps, float(tc)]))[:, cols]
        moved = np.abs(zz[1] - zz[0]) > 0
        last[moved] = np.maximum(last[moved], float(tc))
    # a planned trajectory's motions (an optimal or minimum-time plan is one motion of many spline pieces)
    motions = getattr(bound, "motions", None)
    for a, T in (motions if motions is not None else getattr(bound, "segments", None)) or ():
        if float(a) > t_end:
            continue
        zz = bound.z(np.linspace(float(a), float(a) + float(T), 9))[:, cols]
        moved = np.ptp(zz, axis=0) > 0
        last[moved] = np.maximum(last[moved], float(a))
    return last


def _rounding_step(step: float, after: float, before: float, width: float) -> bool:
    """Whether a reference step is no step: zero, or within rounding of the output's magnitude.

    Magnitude: the larger of ``|after|``, ``|before|`` and the output's range width (NaN when it has
    none) [output unit]; a step up to ``_ROUNDING_STEPS`` times its spacing of floats (e.g. a setpoint
    0.0032 * 590 against the initial value computed from x0) is rounding's.
    """
    size = max(abs(float(after)), abs(float(before)), float(width) if math.isfinite(width) else 0.0)
    return not (step > _ROUNDING_STEPS * float(np.spacing(size)))


def _range_width(maps: FlatnessMaps, i: int) -> float:
    """The verification range width of flat output i when it is a state (NaN otherwise)."""
    import casadi as ca

    y = ca.vertcat(*maps.system.flat_output)[i]
    for s in maps.system.states:
        if ca.is_equal(y, s.symbol, 1):
            lo, hi = (float(v) for v in s.range)
            return hi - lo if math.isfinite(hi - lo) else math.nan
    return math.nan


def tracking_metrics(
    result: Any,
    reference: Any,
    maps: FlatnessMaps,
    *,
    band: float = 0.02,
    band_abs: Mapping[str, float] | None = None,
    since: float | None = None,
    skip: float = 0.0,
) -> TrackingMetrics:
    """Peak, RMS and settling time of each flat output's tracking error (module docstring).

    Parameters
    ----------
    result : SimulationResult
        The run.
    reference : Reference
        What was tracked (a Setpoint, a FlatTrajectory, ...).
    maps : FlatnessMaps
        The simulated system's maps.
    band : float
        Settling band as a fraction of each output's step at ``since`` (default 2 %).
    band_abs : mapping of output name to band, optional
        Absolute bands [output unit], overriding ``band``.
    since : float, optional
        Start of the settling measurement of every output [s] (default: each output's own last
        reference change, t_0 for a constant one).
    skip : float
        Peak and RMS over t_k >= skip [s].

    Raises
    ------
    ConfigurationError
        ``band`` is not in (0, 1), a band_abs value is not > 0, or the result and maps disagree.
    UnknownOptionError
        ``band_abs`` names no flat output.
    """
    if not (isinstance(band, (int, float)) and 0.0 < float(band) < 1.0):
        raise ConfigurationError(f"tracking_metrics: band must be a fraction in (0, 1) of the step, received {band!r}.")
    names = tuple(maps.system.output_names)
    for k, v in (band_abs or {}).items():
        if k not in names:
            raise UnknownOptionError("flat output in band_abs", k, names)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigurationError(f"tracking_metrics: band_abs[{k!r}] must be > 0, received {v!r}.")
    bound = _bind(reference, maps)
    y, yr = tracking_errors(result, bound, maps)
    t = np.asarray(result.t, dtype=float)
    e = y - yr
    cols = output_offsets(maps)
    # the last change inside the run (a step scheduled after its end does not count)
    starts = (_output_changes(bound, cols, float(t[0]), float(t[-1])) if since is None
              else np.full(len(names), float(since)))
    after = yr[-1]
    win = t >= skip
    units = {s.name: s.unit for s in maps.system.states}
    stats = []
    for i, name in enumerate(names):
        t_since = float(starts[i])
        if t_since > float(t[0]) or since is not None:
            before = bound.z(np.array([t_since - 1e-9 * max(1.0, abs(t_since))]))[0, cols][i]
        else:  # a constant reference: the step is from the output's initial value
            before = float(y[0, i])
        step = abs(after[i] - before)
        width = _range_width(maps, i)
        if band_abs and name in band_abs:
            b = float(band_abs[name])
        else:  # no step (or one of rounding's size): the output's range, else its size, sets the scale
            scale = step if not _rounding_step(step, after[i], before, width) else width
            if not (scale > 0):
                scale = abs(float(after[i])) or float(np.max(np.abs(e[:, i])))
            b = band * scale
        out = (np.abs(e[:, i]) > b) & (t >= t_since)
        if not out.any():
            ts = 0.0
        elif out[-1]:
            ts = math.inf
        else:
            last = int(np.nonzero(out)[0][-1])
            ts = float(t[last + 1] - t_since)
        ei = e[win, i]
        unit = _output_unit(maps, i, units)
        stats.append(TrackingStats(name, unit, float(np.max(np.abs(ei))), float(np.sqrt(np.mean(ei**2))),
                                   float(e[-1, i]), b, ts, t_since))
    return TrackingMetrics(str(getattr(result, "controller_name", "")), tuple(stats))


def _output_unit(maps: FlatnessMaps, i: int, units: Mapping[str, str]) -> str:
    """The unit of flat output i when it is one of the states (else "")."""
    import casadi as ca

    y = ca.vertcat(*maps.system.flat_output)[i]
    for s in maps.system.states:
        if ca.is_equal(y, s.symbol, 1):
            return units[s.name]
    return ""


def tracking_cost(
    result: Any,
    reference: Any,
    maps: FlatnessMaps,
    Q: Any,
    R: Any,
    *,
    v: np.ndarray | None = None,
    quantity_weights: Mapping[str, float] | None = None,
) -> float:
    """The closed-loop tracking cost J of a run (module docstring).

    Parameters
    ----------
    result : SimulationResult
        The run; v from ``result.v`` unless given (e.g. for NMPC, ``flat_input`` of its u is
        computed here when the result has no v).
    reference : Reference
        What was tracked.
    maps : FlatnessMaps
        The simulated system's maps.
    Q, R : array_like or mapping
        Weights on x and v, as :func:`flatmpc.metrics.closed_loop_cost` takes them.
    v : numpy.ndarray, shape (N, nu), optional
        Auxiliary input to use instead of ``result.v``.
    quantity_weights : mapping, optional
        Absolute weights on the logged quantities.
    """
    bound = _bind(reference, maps)
    x = np.asarray(result.x, dtype=float)
    u = np.asarray(result.u, dtype=float)
    n = u.shape[0]
    t = np.asarray(result.t, dtype=float)[:n]
    D = _dbar(result, maps)[:n]
    p = maps.system.p_default
    if v is None and result.v is not None:
        vv = np.asarray(result.v, dtype=float)
    elif v is None:
        fi = maps.flat_input.map(n)
        vv = np.array(fi(x[:n].T, u.T, D.T, np.tile(p[:, None], (1, n))), dtype=float).reshape(-1, n).T
    else:
        vv = np.asarray(v, dtype=float)
    if vv.shape != u.shape:
        raise DimensionError(f"tracking_cost: v must have shape {u.shape}, received {vv.shape}.")
    Xr, _ = bound.state_input(t, D, p)
    Vr = bound.v(t)
    Qm = _weight_matrix(Q, tuple(result.state_names), "Q")
    Rm = _weight_matrix(R, tuple(result.input_names), "R")
    ex, ev = x[:n] - Xr, vv - Vr
    J = float(np.einsum("ki,ij,kj->", ex, Qm, ex) + np.einsum("ki,ij,kj->", ev, Rm, ev))
    if quantity_weights:
        qn = tuple(result.quantity_names)
        for k, w in quantity_weights.items():
            if k not in qn:
                raise UnknownOptionError("quantity in tracking_cost quantity_weights", k, qn)
            J += float(w) * float(np.sum(np.asarray(result.q, dtype=float)[:n, qn.index(k)] ** 2))
    if not math.isfinite(J):
        raise ConfigurationError("tracking_cost: J is not finite; the run diverged or the weights are not finite.")
    return J


def tracking_table(runs: Sequence[tuple[str, TrackingMetrics]]) -> str:
    """An aligned text table: one row per run and flat output (peak, RMS, settling time, band)."""
    head = ["run", "output", "peak", "RMS", "final", "settling [s]", "band"]
    rows = [head]
    for label, tm in runs:
        for s in tm.outputs:
            u = f" {s.unit}" if s.unit else ""
            if s.settling_time == math.inf:
                st = f"not settled (e = {s.final:.3g}{u})"
            elif math.isnan(s.settling_time):
                st = "undefined (no band)"
            else:
                st = f"{s.settling_time:.4g}"
            band = f"{s.band:.4g}{u}" if math.isfinite(s.band) else "none"
            rows.append([label, s.output, f"{s.peak:.4g}{u}", f"{s.rms:.4g}{u}", f"{s.final:.3g}{u}", st, band])
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
