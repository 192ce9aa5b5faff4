"""Planned flat trajectories: rest-to-rest motions of the flat outputs (point to point).

Call contract
-------------
``plan_point_to_point(maps, start, end, T, t0=0.0) -> FlatTrajectory`` moves each flat output
y_i (relative degree r_i) from ``start`` to ``end`` over [t0, t0 + T] along the polynomial of
degree 2 r_i + 1 in ``s = (t - t0) / T`` that matches y_i, y_i', ..., y_i^(r_i) at both ends, so
z and v = y^(r) are continuous (the anchor is python-control's ``flatsys.point_to_point``).
``start`` and ``end`` are setpoints (mapping every flat output name to a value: at rest, all
derivatives and v zero) or states (mapping every state name to a value, or an array (nx,):
z from ``to_flat``, v = 0). Before t0 the start point holds, after t0 + T the end point;
``traj.then(end, T, t0=None)`` appends the next motion from the end point (t0 default: the end
of the last one).

A :class:`FlatTrajectory` is a reference (:mod:`flatmpc.references.base`): ``.z(t)``,
``.v(t)``, ``.x(t, dbar)``, ``.u(t, dbar)`` and ``.fill(times, Z, V)``. :meth:`FlatTrajectory.check`
samples the planned state and input and reports every signal that leaves its limits (the
signal, the first time it leaves, the worst value and its time).

The end points must lie in the verification box of the maps (the states' and inputs'
``Signal.range``, or the ``box`` passed to ``derive_flatness`` and here): outside it the maps
are not verified, and the planner refuses (ConfigurationError naming the argument).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError, reraise_interrupt
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import BoundReference, MissingNameError, output_offsets

__all__ = ["FlatTrajectory", "LimitViolation", "plan_point_to_point"]

Point = Mapping[str, float] | Sequence[float] | np.ndarray
"""A setpoint {output: value}, or a state {state: value} / array (nx,)."""


@dataclass(frozen=True)
class LimitViolation:
    """Where a planned signal leaves its limits.

    Attributes
    ----------
    signal : str
        State or input name.
    kind : str
        ``"state"`` or ``"input"``.
    unit : str
        The signal's unit.
    lo, hi : float
        The limits [unit].
    t_first : float
        First sampled time outside [lo, hi] [s].
    t_worst : float
        Time of the largest excursion [s].
    value : float
        The value at ``t_worst`` [unit].
    source : str
        Which bound: ``"limit"`` (a physical limit: ``Signal.limits``, the scenario's or one
        given), ``"range"`` (the verification ``Signal.range``), "" when not said.
    """

    signal: str
    kind: str
    unit: str
    lo: float
    hi: float
    t_first: float
    t_worst: float
    value: float
    source: str = ""

    def __str__(self) -> str:
        src = {"limit": " [limit]", "range": " [verification range]"}.get(self.source, "")
        if not np.isfinite(self.value):  # the plan's flat coordinates have no state (or input) there
            return (f"{self.kind} {self.signal} leaves [{self.lo:g}, {self.hi:g}] {self.unit} at t = "
                    f"{self.t_first:.4g} s and has no value at t = {self.t_worst:.4g} s: the plan leaves the region "
                    f"where the flatness maps have a solution (too fast a motion){src}")
        return (f"{self.kind} {self.signal} leaves [{self.lo:g}, {self.hi:g}] {self.unit} at t = {self.t_first:.4g} s "
                f"(worst {self.value:.4g} {self.unit} at t = {self.t_worst:.4g} s){src}")


@dataclass(frozen=True, eq=False)
class _Segment:
    """One motion over [t0, t0 + T]: ``[z; v](t) = C @ s^k`` with s = (t - t0) / T, k = 0..n-1."""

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


class FlatTrajectory(BoundReference):
    """Planned motion of the flat outputs, piecewise polynomial (module docstring).

    Built by :func:`plan_point_to_point` and :meth:`then`; not constructed directly.

    Attributes
    ----------
    maps : FlatnessMaps
        The maps it was planned with.
    t_start, t_end : float
        Start of the first and end of the last motion [s].
    """

    constant = False

    def __init__(self, maps: FlatnessMaps, segments: tuple[_Segment, ...], start_z: np.ndarray, end_z: np.ndarray,
                 box: Mapping[str, tuple[float, float]] | None, p: np.ndarray, dbar: np.ndarray) -> None:
        self.maps = maps
        self._segments = segments
        self._cols = output_offsets(maps)
        self._nz = maps.nz
        self._start_z, self._end_z = start_z, end_z
        self._box, self._plan_p, self._plan_dbar = box, p, dbar
        self.t_start = segments[0].t0
        self.t_end = segments[-1].t0 + segments[-1].T

    @property
    def segments(self) -> tuple[tuple[float, float], ...]:
        """(t0, T) of each motion [s]."""
        return tuple((s.t0, s.T) for s in self._segments)

    def varying_window(self) -> tuple[float, float]:
        """[t_start, t_end]: outside it a point is held."""
        return (self.t_start, self.t_end)

    def constant_on(self, a: float, b: float) -> bool:
        """True when [a, b] lies outside every motion (a point is held there)."""
        return all(b <= s.t0 or a >= s.t0 + s.T for s in self._segments)

    def fill(self, times: np.ndarray, Z: np.ndarray, V: np.ndarray) -> None:
        """z_ref(times) into Z (n, nz) and v_ref(times) into V (n, nu)."""
        times = np.asarray(times, dtype=float)
        segs = self._segments
        # the segment that governs each time: the last one starting at or before it (the first before all)
        starts = np.array([s.t0 for s in segs])
        idx = np.searchsorted(starts, times, side="right") - 1
        np.maximum(idx, 0, out=idx)
        nz = self._nz
        for m, seg in enumerate(segs):
            sel = idx == m
            if not sel.any():
                continue
            s = np.clip((times[sel] - seg.t0) / seg.T, 0.0, 1.0)
            vals = np.power.outer(s, np.arange(seg.C.shape[1])) @ seg.C.T  # (n, nz + nu)
            Z[sel] = vals[:, :nz]
            V[sel] = vals[:, nz:]

    # ------------------------------------------------------------------ composition
    def then(self, end: Point, T: float, t0: float | None = None) -> FlatTrajectory:
        """This trajectory followed by a motion from its end point to ``end`` over [t0, t0 + T].

        ``t0`` defaults to :attr:`t_end`; it must not be earlier.
        """
        t0 = self.t_end if t0 is None else t0
        if not (isinstance(t0, (int, float)) and math.isfinite(t0) and t0 >= self.t_end):
            raise ConfigurationError(
                f"then: t0 must be a finite time >= the end of the previous motion ({self.t_end:g} s), received "
                f"{t0!r}. Start the next motion after the previous one."
            )
        nxt = _plan(self.maps, self._end_z, end, T, float(t0), self._box, self._plan_p, self._plan_dbar,
                    start_is_z=True)
        return FlatTrajectory(self.maps, self._segments + nxt._segments, self._start_z, nxt._end_z, self._box,
                              self._plan_p, self._plan_dbar)

    # ------------------------------------------------------------------ limits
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
        limits : mapping of state or input name to (lo, hi), optional
            Limits in each signal's unit (only these are checked). None: the declared physical
            limits (``Signal.limits``, overridden by ``scenario.limits`` when a scenario is
            given) and every state's and input's verification ``Signal.range``; a signal that
            leaves both is reported once, against its limit.
        scenario : Scenario, optional
            With ``limits=None``: its limits override the system's declared ones.
        dbar : numpy.ndarray, optional
            Disturbance and derivatives the plan is mapped with (default zero).
        n_per_motion : int
            Samples per motion (the held end points are checked too).

        Returns
        -------
        list of LimitViolation
            One per violated signal, states first, in system order.

        Raises
        ------
        UnknownOptionError
            A limit names no state or input.
        ConfigurationError
            A limit is not a pair lo <= hi, or is NaN.
        """
        system = self.maps.system
        states = {s.name: ("state", i, s) for i, s in enumerate(system.states)}
        inputs = {s.name: ("input", i, s) for i, s in enumerate(system.inputs)}
        signals = {**states, **inputs}
        layers: list[tuple[str, Mapping[str, tuple[float, float]]]]
        if limits is None:
            from flatmpc.scenario import Limits

            declared = (scenario.resolve_limits(system) if scenario is not None else Limits.resolve(system)).names
            layers = [("limit", {k: tuple(v) for k, v in declared.items() if k in signals}),
                      ("range", {n: tuple(s.range) for n, (_, _, s) in signals.items()})]
        else:
            layers = [("", limits)]
        for k, lim in layers[0][1].items():
            if k not in signals:
                raise UnknownOptionError("signal in check(limits)", k, list(signals),
                                         hint="Limits name states and inputs.")
            try:
                lo, hi = (float(v) for v in lim)
            except (TypeError, ValueError):
                raise ConfigurationError(f"check: limits[{k!r}] must be (lo, hi), received {lim!r}.") from None
            if math.isnan(lo) or math.isnan(hi):
                raise ConfigurationError(
                    f"check: limits[{k!r}] is NaN, received ({lo}, {hi}); give numbers (-inf/inf for no bound)."
                )
            if not lo <= hi:
                raise ConfigurationError(f"check: limits[{k!r}] needs lo <= hi, received ({lo}, {hi}).")
        n = max(int(n_per_motion), 2)
        times = np.unique(np.concatenate([np.linspace(s.t0, s.t0 + s.T, n) for s in self._segments]))
        X, U = self.state_input(times, dbar if dbar is not None else self._plan_dbar, self._plan_p)
        out = []
        for name in [*states, *inputs]:
            kind, i, sig = signals[name]
            vals = (X if kind == "state" else U)[:, i]
            for source, layer in layers:
                if name not in layer:
                    continue
                lo, hi = (float(v) for v in layer[name])
                exc = np.maximum(vals - hi, lo - vals)
                if np.any(exc > 0) or not np.all(np.isfinite(vals)):
                    exc = np.where(np.isfinite(exc), exc, np.inf)
                    first = int(np.argmax(exc > 0))
                    worst = int(np.argmax(exc))
                    out.append(LimitViolation(name, kind, sig.unit, lo, hi, float(times[first]), float(times[worst]),
                                              float(vals[worst]), source))
                    break  # one report per signal: the first layer (the physical limit) it leaves
        return out

    def __repr__(self) -> str:
        names = self.maps.system.output_names
        a = ", ".join(f"{n}={self._start_z[c]:.4g}" for n, c in zip(names, self._cols, strict=True))
        b = ", ".join(f"{n}={self._end_z[c]:.4g}" for n, c in zip(names, self._cols, strict=True))
        return (f"FlatTrajectory({a} -> {b}, {len(self._segments)} motion(s) over "
                f"[{self.t_start:g}, {self.t_end:g}] s)")


# ---------------------------------------------------------------------- planning
def _box(maps: FlatnessMaps, box: Mapping[str, tuple[float, float]] | None) -> dict[str, tuple[float, float]]:
    system = maps.system
    out = {s.name: (float(s.range[0]), float(s.range[1])) for s in (*system.states, *system.inputs)}
    for k, v in (box or {}).items():
        if k in out:
            out[k] = (float(v[0]), float(v[1]))
    return out


def _point_z(maps: FlatnessMaps, point: Point, what: str, p: np.ndarray, dbar: np.ndarray) -> np.ndarray:
    """Flat coordinates of a setpoint (at rest) or a state, validated."""
    system = maps.system
    outputs, states = tuple(system.output_names), tuple(system.state_names)
    if isinstance(point, Mapping):
        keys = [str(k) for k in point]
        for k in keys:
            v = point[k]
            if not (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                    and math.isfinite(float(v))):
                raise ConfigurationError(
                    f"plan_point_to_point: {what}[{k!r}] must be a finite number, received {v!r}. Give a value in the "
                    "signal's unit."
                )
        if keys and all(k in outputs for k in keys):
            missing = [n for n in outputs if n not in keys]
            if missing:
                raise MissingNameError("flat output", what, missing, outputs,
                                       hint=f"Give every flat output of {system.name!r}.")
            z = np.zeros(maps.nz)
            for c, n in zip(output_offsets(maps), outputs, strict=True):
                z[c] = float(point[n])
            return z
        if keys and all(k in states for k in keys):
            missing = [n for n in states if n not in keys]
            if missing:
                raise MissingNameError("state", what, missing, states,
                                       hint=f"A state point names every state of {system.name!r}.")
            x = system.state_vector({k: float(point[k]) for k in keys})
        else:
            bad = next((k for k in keys if k not in outputs and k not in states), keys[0] if keys else "")
            raise UnknownOptionError(
                f"flat output in {what}", bad, outputs,
                hint=f"{what} names every flat output (a setpoint at rest) or states of {system.name!r} "
                f"({', '.join(states)}), not a mix.",
            )
    else:
        x = np.asarray(point, dtype=float).reshape(-1)
        if x.shape != (system.nx,):
            raise DimensionError(
                f"plan_point_to_point: {what} as a state must have shape ({system.nx},) "
                f"({', '.join(states)}), received {np.shape(point)}. Or give a setpoint {{output: value}}."
            )
        if not np.all(np.isfinite(x)):
            raise ConfigurationError(f"plan_point_to_point: {what} must be finite, received {x.tolist()}.")
    _check_not_singular(maps, x, what, p, dbar)
    return np.asarray(maps.to_flat(x, dbar, p), dtype=float).reshape(-1)


def _check_not_singular(maps: FlatnessMaps, x: np.ndarray, what: str, p: np.ndarray, dbar: np.ndarray) -> None:
    """A state where the decoupling matrix vanishes cannot start or end a plan through the flat output."""
    ver = maps.verification
    if maps.decoupling is None or not ver.decoupling_varies or not np.isfinite(ver.decoupling_box_max):
        return
    system = maps.system
    u_mid = np.array([0.5 * (float(s.range[0]) + float(s.range[1])) for s in system.inputs])
    B = np.asarray(maps.decoupling(x, u_mid, dbar, p), dtype=float).reshape(system.nu, system.nu)
    meas = (abs(float(B[0, 0])) if system.nu == 1 else float(np.linalg.svd(B, compute_uv=False)[-1])) \
        if np.all(np.isfinite(B)) else 0.0
    if meas <= ver.singular_tol * ver.decoupling_box_max:
        from flatmpc.errors import SingularityError

        xs = ", ".join(f"{n}={v:.4g}" for n, v in zip(system.state_names, x, strict=True))
        point = dict(zip(system.state_names, (float(v) for v in x), strict=True))
        raise SingularityError(
            f"plan_point_to_point: the {what} state ({xs}) is a singular point of the flatness maps: the decoupling "
            f"matrix dy^(r)/du is {meas:.3g} there ({ver.decoupling_box_max:.3g} elsewhere in the box), so the inputs "
            "do not act on the flat outputs' highest derivatives and no plan through the flat outputs can start or "
            f"end there; a larger box does not help. Give a {what} state where the inputs act (e.g. with the "
            "actuated states away from that value), or bring the system there first with another controller.",
            point=point, value=meas / ver.decoupling_box_max,
        )


def _check_in_box(maps: FlatnessMaps, z: np.ndarray, what: str, box: dict[str, tuple[float, float]],
                  p: np.ndarray, dbar: np.ndarray) -> None:
    system = maps.system
    try:
        x = np.asarray(maps.from_flat(z, dbar, p), dtype=float).reshape(-1)
        u = np.asarray(maps.input_map(x, np.zeros(system.nu), dbar, p), dtype=float).reshape(-1)
    except RuntimeError as exc:  # a Newton map that does not converge: far outside
        reraise_interrupt(exc)
        raise ConfigurationError(
            f"plan_point_to_point: {what} has no state through the maps ({exc}); choose a point inside the "
            "verification box."
        ) from None
    zs = ", ".join(f"{n}={v:.4g}" for n, v in zip(maps.z_names, z, strict=True))
    if not np.all(np.isfinite(x)):
        raise ConfigurationError(
            f"plan_point_to_point: no state has the {what}'s flat coordinates ({zs}) on the branch the maps were "
            f"verified on (the inverse state map finds no solution there: {maps.state_map_note}). Choose {what} "
            "inside the verification box (print(maps) shows it)."
        )
    for sig, val in [*zip(system.states, x, strict=True), *zip(system.inputs, u, strict=True)]:
        lo, hi = box[sig.name]
        if not (np.isfinite(val) and lo <= val <= hi):
            raise ConfigurationError(
                f"plan_point_to_point: {what} ({zs}) maps to {sig.name} = {val:.4g} {sig.unit}, outside the "
                f"verification box [{lo:g}, {hi:g}] {sig.unit} where the flatness maps are verified. Choose "
                f"{what} inside it, or derive the maps with a larger box and pass the same box= here."
            )


def _plan(maps: FlatnessMaps, start: Point | np.ndarray, end: Point, T: float, t0: float,
          box: Mapping[str, tuple[float, float]] | None, p: np.ndarray, dbar: np.ndarray,
          start_is_z: bool = False) -> FlatTrajectory:
    if not (isinstance(T, (int, float, np.integer, np.floating)) and math.isfinite(float(T)) and float(T) > 0):
        raise ConfigurationError(f"plan_point_to_point: T must be a finite duration > 0 [s], received {T!r}.")
    if not (isinstance(t0, (int, float, np.integer, np.floating)) and math.isfinite(float(t0))):
        raise ConfigurationError(f"plan_point_to_point: t0 must be a finite time [s], received {t0!r}.")
    T, t0 = float(T), float(t0)
    b = _box(maps, box)
    z_a = np.asarray(start, dtype=float) if start_is_z else _point_z(maps, start, "start", p, dbar)
    z_b = _point_z(maps, end, "end", p, dbar)
    if not start_is_z:
        _check_in_box(maps, z_a, "start", b, p, dbar)
    _check_in_box(maps, z_b, "end", b, p, dbar)
    nz, nu = maps.nz, len(maps.v_names)
    n = 2 * max(int(r) for r in maps.relative_degrees) + 2
    C = np.zeros((nz + nu, n))
    for i, (c0, r) in enumerate(zip(output_offsets(maps), maps.relative_degrees, strict=True)):
        r = int(r)
        # y^(j) at both ends in normalized time (d/ds = T d/dt), v = y^(r) = 0 at both ends
        a = np.concatenate([z_a[c0 : c0 + r] * T ** np.arange(r), [0.0]])
        e = np.concatenate([z_b[c0 : c0 + r] * T ** np.arange(r), [0.0]])
        c = np.linalg.solve(_poly_matrix(r), np.concatenate([a, e]))
        dc = _derivative_coeffs(c, r) / (T ** np.arange(r + 1))[:, None]  # d^j y / dt^j in s
        C[c0 : c0 + r, : dc.shape[1]] = dc[:r]
        C[nz + i, : dc.shape[1]] = dc[r]
    seg = _Segment(t0, T, C)
    return FlatTrajectory(maps, (seg,), z_a, z_b, box, p, dbar)


def plan_point_to_point(
    maps: FlatnessMaps,
    start: Point,
    end: Point,
    T: float,
    t0: float = 0.0,
    *,
    p: np.ndarray | None = None,
    dbar: np.ndarray | None = None,
    box: Mapping[str, tuple[float, float]] | None = None,
) -> FlatTrajectory:
    """Rest-to-rest motion of the flat outputs from ``start`` to ``end`` over [t0, t0 + T] (module docstring).

    Parameters
    ----------
    maps : FlatnessMaps
        The system's flatness maps.
    start, end : mapping or array
        Setpoints ``{output: value}`` (every flat output) or states ``{state: value}`` / arrays (nx,).
    T : float
        Duration of the motion [s], > 0.
    t0 : float
        Start time [s].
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
        T <= 0 or not finite, t0 not finite, a NaN value, or an end point outside the box.
    UnknownOptionError
        A name in ``start`` / ``end`` is no flat output (nor state), or an output is missing.
    DimensionError
        A state array of the wrong length.
    """
    system = maps.system
    pv = system.p_default if p is None else np.asarray(p, dtype=float).reshape(-1)
    db = np.zeros(maps.n_dbar) if dbar is None else np.asarray(dbar, dtype=float).reshape(-1)
    if db.shape != (maps.n_dbar,):
        raise DimensionError(f"plan_point_to_point: dbar must have shape ({maps.n_dbar},), received {np.shape(dbar)}.")
    return _plan(maps, start, end, T, t0, box, pv, db)
