"""Planned flat trajectories: motions of the flat outputs between end points (point to point).

Call contract
-------------
``plan_point_to_point(maps, start, end, T, t0=0.0) -> FlatTrajectory`` moves each flat output
y_i (relative degree r_i) from ``start`` to ``end`` over [t0, t0 + T] along the polynomial of
degree 2 r_i + 1 in ``s = (t - t0) / T`` that matches y_i, y_i', ..., y_i^(r_i) at both ends, so
z and v = y^(r) are continuous (python-control's ``flatsys.point_to_point`` with its default
basis). The end points (:mod:`flatmpc.references.endpoints`) are setpoints (every flat output,
at rest; derivatives may be named), or states with or without inputs (``{state: value, input:
value}``, an array (nx,) with ``start_input=`` / ``end_input=``): z from ``to_flat``, v from
``flat_input`` (v = 0 without inputs).

What the plan is outside [t0, t0 + T] is stated by ``after=``:

* ``"hold"`` (default): the start point holds before t0, the end point after; both must be at
  rest (every derivative and v zero: an equilibrium), else ConfigurationError;
* ``"continue"``: the flat chain continues with the end's v after T (y^(r) = v held, the
  lower derivatives integrating it) and with the start's v before t0;
* ``"end"``: the plan is defined on [t0, t0 + T] only; reading it outside is an error
  (:class:`PlanEndedError`).

``traj.then(end, T, t0=None)`` appends the next motion from the plan's value at t0 (default:
the end of the last motion). A :class:`FlatTrajectory` is a reference
(:mod:`flatmpc.references.base`): ``.z(t)``, ``.v(t)``, ``.x(t, dbar)``, ``.u(t, dbar)`` and
``.fill(times, Z, V)``. Its motions are pieces of polynomials in each piece's normalized time
(an optimal plan's B-spline is one piece per knot interval). :meth:`FlatTrajectory.check` samples
the planned state, input and quantities and reports every signal that leaves its limits (the
signal, the first time it leaves, the worst value and its time), the limits the plan was planned
under included; where the plan passes a singular point of the maps (the decoupling dv/du
vanishing, e.g. at a rest end or a reversal) it also samples the input's approach to it
(:mod:`flatmpc.references.singular`), and a sample on the point itself, where the input map is
0/0, stands for nothing.

The end points must lie in the verification box of the maps (the states' and inputs'
``Signal.range``, or the ``box`` passed to ``derive_flatness`` and here): outside it the maps
are not verified, and the planner refuses (ConfigurationError naming the argument).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import BoundReference, output_offsets
from flatmpc.references.endpoints import (
    Conditions,
    Point,
    box_of,
    check_in_box,
    end_conditions,
    not_at_rest_error,
)
from flatmpc.references.plan_limits import LimitViolation, limit_layers, quantities_along, violations
from flatmpc.references.singular import defined_samples, singular_samples

__all__ = ["AFTER", "After", "FlatTrajectory", "LimitViolation", "PlanEndedError", "plan_point_to_point"]

After = Literal["hold", "continue", "end"]
AFTER = ("hold", "continue", "end")


class PlanEndedError(ConfigurationError):
    """A plan made with ``after='end'`` was read outside [t_start, t_end]."""


@dataclass(frozen=True, eq=False)
class _Segment:
    """One piece over [t0, t0 + T]: ``[z; v](t) = C @ s^k`` with s = (t - t0) / T, k = 0..n-1."""

    t0: float
    T: float
    C: np.ndarray  # (nz + nu, n): rows z_names then v_names, coefficients in s (time scaling folded in)


def _poly_matrix(r: int) -> np.ndarray:
    """Rows: d^j/ds^j of s^k at s = 0 (j = 0..r), then at s = 1; columns k = 0..2r+1."""
    n = 2 * r + 2
    M = np.zeros((n, n))
    for j in range(r + 1):
        for k in range(j, n):
            c = math.factorial(k) / math.factorial(k - j)
            M[j, k] = c if k == j else 0.0
            M[r + 1 + j, k] = c
    return M


def _derivative_coeffs(c: np.ndarray, r: int) -> np.ndarray:
    """(r + 1, n) array: row j holds the coefficients (low order first, padded) of d^j y / ds^j."""
    n = c.size
    out = np.zeros((r + 1, n))
    cur = c.copy()
    for j in range(r + 1):
        out[j, : cur.size] = cur
        cur = cur[1:] * np.arange(1, cur.size)
    return out


def segment_from_outputs(maps: FlatnessMaps, t0: float, T: float, polys: Sequence[np.ndarray]) -> _Segment:
    """The piece over [t0, t0 + T] [s] whose flat output i is ``sum_k polys[i][k] s^k``, s = (t - t0) / T.

    Each ``polys[i]`` holds the coefficients (low order first) in the piece's normalized time; z and
    v are its derivatives in t.
    """
    nz, nu = maps.nz, len(maps.v_names)
    n = max(max(int(np.size(c)) for c in polys), max(int(r) for r in maps.relative_degrees) + 1)
    C = np.zeros((nz + nu, n))
    for i, (c0, r) in enumerate(zip(output_offsets(maps), maps.relative_degrees, strict=True)):
        r = int(r)
        dc = _derivative_coeffs(np.asarray(polys[i], dtype=float), r) / (T ** np.arange(r + 1))[:, None]
        C[c0 : c0 + r, : dc.shape[1]] = dc[:r]
        C[nz + i, : dc.shape[1]] = dc[r]
    return _Segment(float(t0), float(T), C)


def _chain_tail(maps: FlatnessMaps, t_edge: float, z: np.ndarray, v: np.ndarray) -> _Segment:
    """The flat chain from (z, v) at t_edge with v held: y_i(t) = sum_j y_i^(j) tau^j / j!, tau = t - t_edge."""
    polys = []
    for i, (c0, r) in enumerate(zip(output_offsets(maps), maps.relative_degrees, strict=True)):
        ders = [*z[c0 : c0 + int(r)], v[i]]
        polys.append(np.array([d / math.factorial(j) for j, d in enumerate(ders)]))
    return segment_from_outputs(maps, t_edge, 1.0, polys)


def _eval(seg: _Segment, s: np.ndarray) -> np.ndarray:
    return np.power.outer(s, np.arange(seg.C.shape[1])) @ seg.C.T  # (n, nz + nu)


class FlatTrajectory(BoundReference):
    """Planned motion of the flat outputs, piecewise polynomial (module docstring).

    Built by :func:`plan_point_to_point`, the optimal planners and :meth:`then`; not constructed
    directly.

    Attributes
    ----------
    maps : FlatnessMaps
        The maps it was planned with.
    t_start, t_end : float
        Start of the first and end of the last motion [s].
    after : {"hold", "continue", "end"}
        What the plan is outside [t_start, t_end] (module docstring).
    report : object or None
        What the optimal planners found (:class:`flatmpc.references.optimal.PlanReport`), None
        for a point-to-point plan.
    """

    constant = False

    def __init__(self, maps: FlatnessMaps, segments: tuple[_Segment, ...], start: tuple[np.ndarray, np.ndarray],
                 end: tuple[np.ndarray, np.ndarray], box: Mapping[str, tuple[float, float]] | None, p: np.ndarray,
                 dbar: np.ndarray, *, after: After = "hold", motions: tuple[tuple[float, float], ...] | None = None,
                 limits: Mapping[str, tuple[float, float]] | None = None, report: Any = None) -> None:
        self.maps = maps
        self._segments = segments
        self._cols = output_offsets(maps)
        self._nz = maps.nz
        self._start_z, self._start_v = (np.asarray(a, dtype=float) for a in start)
        self._end_z, self._end_v = (np.asarray(a, dtype=float) for a in end)
        self._box, self._plan_p, self._plan_dbar = box, p, dbar
        self.t_start = segments[0].t0
        self.t_end = segments[-1].t0 + segments[-1].T
        self.after: After = after
        self._motions = motions if motions is not None else tuple((s.t0, s.T) for s in segments)
        from flatmpc.limits import limit_pairs

        self._limits = dict(limit_pairs(limits, "FlatTrajectory") or {})
        self.report = report
        self._tails = (None, None)
        if after == "continue":
            self._tails = (_chain_tail(maps, self.t_start, self._start_z, self._start_v),
                           _chain_tail(maps, self.t_end, self._end_z, self._end_v))

    def _dbar(self, dbar: np.ndarray | None, n: int) -> np.ndarray:
        """dbar for the maps: the given one, else the one the plan was planned at (so ``x``, ``u`` and
        ``state_input`` agree with :meth:`check` and with the plan's own limits)."""
        return super()._dbar(self._plan_dbar if dbar is None else dbar, n)

    @property
    def segments(self) -> tuple[tuple[float, float], ...]:
        """(t0, T) of each polynomial piece [s] (one per point-to-point motion)."""
        return tuple((s.t0, s.T) for s in self._segments)

    @property
    def motions(self) -> tuple[tuple[float, float], ...]:
        """(t0, T) of each planned motion [s] (a motion may be several pieces)."""
        return self._motions

    @property
    def planned_limits(self) -> dict[str, tuple[float, float]]:
        """The limits the plan was planned under (checked by :meth:`check` with the declared ones)."""
        return dict(self._limits)

    def varying_window(self) -> tuple[float, float] | None:
        """[t_start, t_end]: outside it a point is held (None when the plan continues or ends there)."""
        return (self.t_start, self.t_end) if self.after == "hold" else None

    def constant_on(self, a: float, b: float) -> bool:
        """True when [a, b] lies outside every motion and the plan holds a point there."""
        if self.after != "hold":
            return False
        return all(b <= s.t0 or a >= s.t0 + s.T for s in self._segments)

    def fill(self, times: np.ndarray, Z: np.ndarray, V: np.ndarray) -> None:
        """z_ref(times) into Z (n, nz) and v_ref(times) into V (n, nu)."""
        times = np.asarray(times, dtype=float)
        segs = self._segments
        if self.after == "end":
            out = (times < self.t_start) | (times > self.t_end)
            if np.any(out):
                t_bad = float(times[np.argmax(out)])
                raise PlanEndedError(
                    f"reference: the plan is defined on [{self.t_start:g}, {self.t_end:g}] s only (planned with "
                    f"after='end'), read at t = {t_bad:g} s (a controller's horizon reaching past it). Plan with "
                    "after='continue' (the flat chain continues with the last v) or end the run a horizon earlier."
                )
        # the segment that governs each time: the last one starting at or before it (the first before all)
        starts = np.array([s.t0 for s in segs])
        idx = np.searchsorted(starts, times, side="right") - 1
        np.maximum(idx, 0, out=idx)
        nz = self._nz
        for m, seg in enumerate(segs):
            sel = idx == m
            if not sel.any():
                continue
            vals = _eval(seg, np.clip((times[sel] - seg.t0) / seg.T, 0.0, 1.0))
            Z[sel] = vals[:, :nz]
            V[sel] = vals[:, nz:]
        head, tail = self._tails
        for seg, sel in ((head, times < self.t_start), (tail, times > self.t_end)):
            if seg is not None and sel.any():
                vals = _eval(seg, times[sel] - seg.t0)
                Z[sel] = vals[:, :nz]
                V[sel] = vals[:, nz:]
        if self.after == "hold":  # the end points at rest (v may jump there in an optimal plan)
            for z, v, sel in ((self._start_z, self._start_v, times < self.t_start),
                              (self._end_z, self._end_v, times > self.t_end)):
                if sel.any():
                    Z[sel] = z
                    V[sel] = v

    # ------------------------------------------------------------------ composition
    def then(self, end: Point, T: float, t0: float | None = None, *, end_input: Any = None,
             after: After | None = None) -> FlatTrajectory:
        """This trajectory followed by a motion from its value at t0 to ``end`` over [t0, t0 + T].

        ``t0`` defaults to :attr:`t_end`; it must not be earlier (and must equal it for a plan
        that ends, ``after='end'``). ``after`` defaults to this plan's.
        """
        t0 = self.t_end if t0 is None else t0
        if not (isinstance(t0, (int, float)) and math.isfinite(t0) and t0 >= self.t_end):
            raise ConfigurationError(
                f"then: t0 must be a finite time >= the end of the previous motion ({self.t_end:g} s), received "
                f"{t0!r}. Start the next motion after the previous one."
            )
        if self.after == "end" and t0 != self.t_end:
            raise ConfigurationError(
                f"then: this plan ends at {self.t_end:g} s (after='end'), so the next motion must start there; "
                f"received t0 = {t0!r}."
            )
        after = self.after if after is None else after
        z0, v0 = self.flat(float(t0)) if self.after != "end" else (self._end_z, self._end_v)
        nxt = _plan(self.maps, Conditions(z0, v0, "flat"), end, T, float(t0), self._box, self._plan_p,
                    self._plan_dbar, after=after, end_input=end_input)
        return FlatTrajectory(self.maps, self._segments + nxt._segments, (self._start_z, self._start_v),
                              (nxt._end_z, nxt._end_v), self._box, self._plan_p, self._plan_dbar, after=after,
                              motions=self._motions + nxt._motions, limits=self._limits)

    # ------------------------------------------------------------------ limits
    def sample_times(self, n_per_motion: int = 200) -> np.ndarray:
        """Times [s] the limits are checked at: ``n_per_motion`` per piece, the ends included."""
        n = max(int(n_per_motion), 2)
        return np.unique(np.concatenate([np.linspace(s.t0, s.t0 + s.T, n) for s in self._segments]))

    def check(
        self,
        limits: Mapping[str, tuple[float, float]] | None = None,
        *,
        scenario: Any = None,
        dbar: np.ndarray | None = None,
        n_per_motion: int = 200,
    ) -> list[LimitViolation]:
        """The signals whose planned value leaves its limits (empty when the plan stays inside).

        Parameters
        ----------
        limits : mapping of state, input or quantity name to (lo, hi), or Limits, optional
            Limits in each signal's unit (only these are checked; a resolved
            :class:`~flatmpc.scenario.Limits`, e.g. ``Experiment.limits``, checks its named
            ones). None: the declared physical
            limits (``Signal.limits`` and ``Quantity.limits``, overridden by ``scenario.limits``
            when a scenario is given, then by the limits the plan was planned under) and every
            state's and input's verification ``Signal.range``; a signal that leaves both is
            reported once, against its limit.
        scenario : Scenario, optional
            With ``limits=None``: its limits override the system's declared ones.
        dbar : numpy.ndarray, optional
            Disturbance and derivatives the plan is mapped with (default: the plan's, zero).
        n_per_motion : int
            Samples per polynomial piece (the held end points are checked too).

        Returns
        -------
        list of LimitViolation
            One per violated signal: states, then inputs, then quantities, in system order.

        Raises
        ------
        UnknownOptionError
            A limit names no state, input or quantity.
        ConfigurationError
            A limit is not a pair lo <= hi, or is NaN.
        """
        system = self.maps.system
        from flatmpc.limits import limit_pairs

        limits = limit_pairs(limits, "FlatTrajectory.check")  # a resolved Limits: its names
        layers = limit_layers(system, limits, scenario, self._limits)
        times = self.sample_times(n_per_motion)
        db = dbar if dbar is not None else self._plan_dbar
        X, U = self.state_input(times, db, self._plan_p)
        extra = singular_samples(self, times, X, U, db, self._plan_p)
        if extra.size:  # the input's approach to a singular point of the maps, where a grid misses it
            times = np.concatenate([times, extra])
            order = np.argsort(times, kind="stable")
            Xe, Ue = self.state_input(extra, db, self._plan_p)
            times, X, U = times[order], np.vstack([X, Xe])[order], np.vstack([U, Ue])[order]
        keep = defined_samples(self.maps, X, U, db, self._plan_p)
        times, X, U = times[keep], X[keep], U[keep]
        Q = quantities_along(system, X, U, db, self._plan_p)
        return violations(system, times, X, U, Q, layers)

    def __repr__(self) -> str:
        names = self.maps.system.output_names
        a = ", ".join(f"{n}={self._start_z[c]:.4g}" for n, c in zip(names, self._cols, strict=True))
        b = ", ".join(f"{n}={self._end_z[c]:.4g}" for n, c in zip(names, self._cols, strict=True))
        after = "" if self.after == "hold" else f", after={self.after!r}"
        return (f"FlatTrajectory({a} -> {b}, {len(self._motions)} motion(s) over "
                f"[{self.t_start:g}, {self.t_end:g}] s{after})")


# ---------------------------------------------------------------------- planning
def check_after(after: object, where: str = "plan_point_to_point") -> After:
    """``after`` validated (UnknownOptionError naming the valid choices)."""
    if after not in AFTER:
        raise UnknownOptionError(f"{where} after (what follows T)", str(after), AFTER,
                                 hint="'hold' holds a point at rest, 'continue' continues the flat chain with the "
                                 "last v, 'end' ends the plan at T.")
    return after  # type: ignore[return-value]


def check_duration(T: object, t0: object, where: str = "plan_point_to_point") -> tuple[float, float]:
    """(T, t0) as floats after checking T > 0 and both finite (ConfigurationError)."""
    if not (isinstance(T, (int, float, np.integer, np.floating)) and math.isfinite(float(T)) and float(T) > 0):
        raise ConfigurationError(f"{where}: T must be a finite duration > 0 [s], received {T!r}.")
    if not (isinstance(t0, (int, float, np.integer, np.floating)) and math.isfinite(float(t0))):
        raise ConfigurationError(f"{where}: t0 must be a finite time [s], received {t0!r}.")
    return float(T), float(t0)


def resolve_ends(maps: FlatnessMaps, start: Point | Conditions, end: Point | Conditions, box: dict, p: np.ndarray,
                 dbar: np.ndarray, after: After, start_input: Any = None,
                 end_input: Any = None, where: str = "plan_point_to_point") -> tuple[Conditions, Conditions]:
    """Both ends as flat conditions, checked inside the box and, for ``after='hold'``, at rest (messages start
    with ``where``, the function the user called)."""
    ends = []
    for what, point, inp in (("start", start, start_input), ("end", end, end_input)):
        if isinstance(point, Conditions):
            cond = point
        else:
            cond = end_conditions(maps, point, what, p, dbar, inp, where)
            check_in_box(maps, cond, what, box, p, dbar, where)
        if after == "hold" and not cond.at_rest(maps):
            raise not_at_rest_error(maps, cond, what, where)
        ends.append(cond)
    return ends[0], ends[1]


def _plan(maps: FlatnessMaps, start: Point | Conditions, end: Point | Conditions, T: float, t0: float,
          box: Mapping[str, tuple[float, float]] | None, p: np.ndarray, dbar: np.ndarray, *, after: After = "hold",
          start_input: Any = None, end_input: Any = None,
          limits: Mapping[str, tuple[float, float]] | None = None) -> FlatTrajectory:
    T, t0 = check_duration(T, t0)
    after = check_after(after)
    a, e = resolve_ends(maps, start, end, box_of(maps, box), p, dbar, after, start_input, end_input)
    polys = []
    for i, (c0, r) in enumerate(zip(output_offsets(maps), maps.relative_degrees, strict=True)):
        r = int(r)
        # y^(j) at both ends in normalized time (d/ds = T d/dt), j = 0..r (v = y^(r) last)
        sc = T ** np.arange(r + 1)
        ya = np.concatenate([a.z[c0 : c0 + r], [a.v[i]]]) * sc
        yb = np.concatenate([e.z[c0 : c0 + r], [e.v[i]]]) * sc
        polys.append(np.linalg.solve(_poly_matrix(r), np.concatenate([ya, yb])))
    seg = segment_from_outputs(maps, t0, T, polys)
    return FlatTrajectory(maps, (seg,), (a.z, a.v), (e.z, e.v), box, p, dbar, after=after, limits=limits)


def plan_vectors(maps: FlatnessMaps, p: np.ndarray | None, dbar: np.ndarray | None,
                 where: str = "plan_point_to_point") -> tuple[np.ndarray, np.ndarray]:
    """(p, dbar) as arrays (defaults: ``system.p_default``, zero), shapes checked."""
    pv = maps.system.p_default if p is None else np.asarray(p, dtype=float).reshape(-1)
    db = np.zeros(maps.n_dbar) if dbar is None else np.asarray(dbar, dtype=float).reshape(-1)
    if db.shape != (maps.n_dbar,):
        raise DimensionError(f"{where}: dbar must have shape ({maps.n_dbar},), received {np.shape(dbar)}.")
    if pv.shape != (maps.system.n_p,):
        raise DimensionError(f"{where}: p must have shape ({maps.system.n_p},), received {np.shape(p)}.")
    return pv, db


def plan_point_to_point(
    maps: FlatnessMaps,
    start: Point,
    end: Point,
    T: float,
    t0: float = 0.0,
    *,
    start_input: Mapping[str, float] | Sequence[float] | np.ndarray | None = None,
    end_input: Mapping[str, float] | Sequence[float] | np.ndarray | None = None,
    after: After = "hold",
    p: np.ndarray | None = None,
    dbar: np.ndarray | None = None,
    box: Mapping[str, tuple[float, float]] | None = None,
) -> FlatTrajectory:
    """Motion of the flat outputs from ``start`` to ``end`` over [t0, t0 + T] (module docstring).

    Parameters
    ----------
    maps : FlatnessMaps
        The system's flatness maps.
    start, end : mapping or array
        Setpoints ``{output: value}`` (every flat output; derivatives such as ``y_d1`` optional,
        zero when not named), or states ``{state: value}`` / arrays (nx,), optionally with every
        input (named in the mapping, or ``start_input`` / ``end_input``).
    T : float
        Duration of the motion [s], > 0.
    t0 : float
        Start time [s].
    start_input, end_input : mapping or array, optional
        The inputs at the ends, with a state point (v = flat_input(x, u)); without them v = 0.
    after : {"hold", "continue", "end"}
        What the plan is outside [t0, t0 + T]: ``"hold"`` the end points (they must be at rest),
        ``"continue"`` the flat chain with the end's (start's) v held, ``"end"`` nothing (reading
        it there is an error).
    p : numpy.ndarray, optional
        Parameters (default ``system.p_default``).
    dbar : numpy.ndarray, optional
        Disturbance and derivatives for the end points' states and :meth:`FlatTrajectory.check`
        (default zero).
    box : mapping of name to (lo, hi), optional
        The verification box, if the maps were derived with one (default: the signals' ranges).

    Returns
    -------
    FlatTrajectory

    Raises
    ------
    ConfigurationError
        T <= 0 or not finite, t0 not finite, a NaN value, an end point outside the box, or an
        end point in motion with ``after='hold'``.
    UnknownOptionError
        A name in ``start`` / ``end`` is no flat output (nor state), or an output is missing;
        an unknown ``after``.
    DimensionError
        A state or input array of the wrong length.
    """
    pv, db = plan_vectors(maps, p, dbar)
    return _plan(maps, start, end, T, t0, box, pv, db, after=after, start_input=start_input, end_input=end_input)
