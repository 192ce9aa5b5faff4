"""The reference protocol: what a controller tracks instead of the flat origin.

Call contract
-------------
A *reference* is a specification on the flat outputs' names (:class:`~flatmpc.references.Setpoint`)
or an already planned motion (:class:`~flatmpc.references.FlatTrajectory`). A controller binds
it once, in its constructor, to its system's flatness maps::

    bound = reference.bind(maps)           # BoundReference; FlatMPCError on a mismatch

and then reads, per control step, the reference over its horizon into preallocated buffers::

    bound.fill(times, Z, V)                # times (n,) [s]; Z (n, nz), V (n, nu) written in place

==========  ==========  ==============================================================
symbol      shape       meaning
==========  ==========  ==============================================================
z_ref       (nz,)       flat coordinates of the reference, ordered as ``maps.z_names``
                        (for each output y_i, y_i', ..., y_i^(r_i - 1))
v_ref       (nu,)       y_ref^(r) [unit of y^(r)], ordered as ``maps.v_names``
x_ref       (nx,)       ``maps.from_flat(z_ref, dbar)``: the state along the reference
u_ref       (nu,)       ``maps.input_map(x_ref, v_ref, dbar)``: the input along it
==========  ==========  ==============================================================

``x_ref`` and ``u_ref`` depend on the disturbance (a setpoint of the flat output is held by a
different state and input under another load); :meth:`BoundReference.x` and
:meth:`BoundReference.u` take the dbar to use (default zero). Regulation to the flat origin
(``reference=None``) stays every controller's default.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps

__all__ = [
    "BoundReference",
    "FunctionReference",
    "HorizonReader",
    "Reference",
    "ReferenceStates",
    "check_reference",
    "output_offsets",
]


@runtime_checkable
class Reference(Protocol):
    """Anything a controller can track: bound once to the flatness maps."""

    def bind(self, maps: FlatnessMaps) -> BoundReference:
        """The reference for these maps (checks the output names and dimensions)."""
        ...


def check_reference(reference: object, where: str) -> None:
    """Raise ConfigurationError unless ``reference`` is None or has a ``bind(maps)`` method.

    Parameters
    ----------
    reference : object
        The value given for a ``reference`` option.
    where : str
        Name of the option, for the message (e.g. ``"MPCDFOptions.reference"``).
    """
    if reference is not None and not callable(getattr(reference, "bind", None)):
        raise ConfigurationError(
            f"{where}: expected a reference (flatmpc.references.Setpoint, a FlatTrajectory from "
            f"plan_point_to_point, or None for the flat origin), received {type(reference).__name__}. "
            "Wrap setpoint values as Setpoint({'y': value}), a function t -> (z_ref, v_ref) as FunctionReference(f)."
        )


class MissingNameError(UnknownOptionError):
    """Names that must all be given (every flat output of a setpoint, every state of a point) are missing.

    An :class:`~flatmpc.errors.UnknownOptionError` (a usage error, exit code 2 in the CLI)
    whose message says what is missing rather than "unknown".
    """

    def __init__(self, kind: str, where: str, missing: Sequence[str], valid: Sequence[str], hint: str = "") -> None:
        super().__init__(f"{kind} in {where}", str(missing[0]), list(valid), hint)
        self.missing = tuple(missing)
        msg = (f"missing {kind} in {where} {', '.join(repr(m) for m in missing)}; expected all of: "
               f"{', '.join(valid)}.")
        self.args = (f"{msg} {hint}" if hint else msg,)


def output_offsets(maps: FlatnessMaps) -> list[int]:
    """Index of each flat output's y_i in z (its chain starts there), one per output."""
    off, out = 0, []
    for r in maps.relative_degrees:
        out.append(off)
        off += int(r)
    return out


class BoundReference(ABC):
    """A reference bound to one system's flatness maps (see the module docstring).

    Subclasses implement :meth:`fill`; everything else follows from it and the maps.

    Attributes
    ----------
    maps : FlatnessMaps
        The maps it is bound to.
    constant : bool
        True when z_ref and v_ref do not depend on t (a controller may then read them once).
    """

    maps: FlatnessMaps
    constant: bool = False

    @abstractmethod
    def fill(self, times: np.ndarray, Z: np.ndarray, V: np.ndarray) -> None:
        """Write z_ref(times) into Z (n, nz) and v_ref(times) into V (n, nu), in place."""

    def constant_on(self, a: float, b: float) -> bool:
        """True when z_ref and v_ref take one value on all of [a, b] [s] (False when unsure).

        Lets :class:`HorizonReader` skip re-reading a stepped setpoint between its steps.
        """
        return bool(self.constant)

    def varying_window(self) -> tuple[float, float] | None:
        """[a, b] [s] outside which the reference is held (a planned motion), or None (unknown / none).

        :class:`HorizonReader` tabulates the reference over it once, on the controller's grid.
        """
        return None

    def bind(self, maps: FlatnessMaps) -> BoundReference:
        """This reference, after checking that ``maps`` describe the same flat outputs."""
        mine = self.maps
        if maps is not mine and (
            tuple(maps.z_names) != tuple(mine.z_names) or tuple(maps.v_names) != tuple(mine.v_names)
        ):
            raise ConfigurationError(
                f"reference: it was planned for flat coordinates {', '.join(mine.z_names)} of "
                f"{mine.system.name!r}, received maps with {', '.join(maps.z_names)} of {maps.system.name!r}. "
                "Plan it with the maps of the controlled system."
            )
        return self

    # ------------------------------------------------------------------ evaluation
    def _times(self, t: float | np.ndarray) -> tuple[np.ndarray, bool]:
        ta = np.asarray(t, dtype=float)
        scalar = ta.ndim == 0
        ta = ta.reshape(-1)
        if not np.all(np.isfinite(ta)):
            raise ConfigurationError(f"reference: times must be finite [s], received {t!r}.")
        return ta, scalar

    def flat(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(z_ref, v_ref) at time(s) t [s]: shapes (nz,), (nu,) for a scalar t, else (n, nz), (n, nu)."""
        ta, scalar = self._times(t)
        Z = np.zeros((ta.size, self.maps.nz))
        V = np.zeros((ta.size, len(self.maps.v_names)))
        self.fill(ta, Z, V)
        return (Z[0], V[0]) if scalar else (Z, V)

    def z(self, t: float | np.ndarray) -> np.ndarray:
        """z_ref at time(s) t [s], shape (nz,) or (n, nz)."""
        return self.flat(t)[0]

    def v(self, t: float | np.ndarray) -> np.ndarray:
        """v_ref at time(s) t [s], shape (nu,) or (n, nu) [unit of y^(r)]."""
        return self.flat(t)[1]

    def _dbar(self, dbar: np.ndarray | None, n: int) -> np.ndarray:
        nb = self.maps.n_dbar
        if dbar is None:
            return np.zeros((n, nb))
        d = np.asarray(dbar, dtype=float)
        if d.ndim == 1:
            d = np.tile(d, (n, 1))
        if d.shape != (n, nb):
            raise DimensionError(
                f"reference: dbar must have shape ({nb},) or ({n}, {nb}) ({', '.join(self.maps.dbar_names)}), "
                f"received {np.shape(dbar)}."
            )
        return d

    def state_input(
        self, t: float | np.ndarray, dbar: np.ndarray | None = None, p: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(x_ref, u_ref) at time(s) t through the maps, with dbar (default zero; a planned trajectory's: the
        one it was planned at) and p (default p_default).

        Shapes (nx,), (nu,) for a scalar t, else (n, nx), (n, nu).
        """
        ta, scalar = self._times(t)
        Z, V = self.flat(ta)
        D = self._dbar(dbar, ta.size)
        pv = self.maps.system.p_default if p is None else np.asarray(p, dtype=float).reshape(-1)
        n = ta.size
        ff = self.maps.from_flat.map(n)
        X = np.array(ff(Z.T, D.T, np.tile(pv[:, None], (1, n))), dtype=float).reshape(-1, n).T
        im = self.maps.input_map.map(n)
        U = np.array(im(X.T, V.T, D.T, np.tile(pv[:, None], (1, n))), dtype=float).reshape(-1, n).T
        return (X[0], U[0]) if scalar else (X, U)

    def x(self, t: float | np.ndarray, dbar: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
        """x_ref = from_flat(z_ref(t), dbar) [state units], shape (nx,) or (n, nx)."""
        return self.state_input(t, dbar, p)[0]

    def u(self, t: float | np.ndarray, dbar: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
        """u_ref = input_map(x_ref, v_ref, dbar) [input units], shape (nu,) or (n, nu)."""
        return self.state_input(t, dbar, p)[1]


class HorizonReader:
    """z_ref / v_ref of a bound reference at ``t + Ts * offsets`` into fixed buffers (no allocation
    for a constant reference after construction).

    Parameters
    ----------
    reference : BoundReference
        The bound reference.
    Ts : float
        Sample time [s].
    offsets : sequence of int
        Sample offsets k of the times t + k Ts to read (e.g. 1..Np for predicted states).
    Z, V : numpy.ndarray, optional
        Buffers (n, nz) and (n, nu) to write into (views into a controller's own arrays); allocated
        when not given.

    A reference with a :meth:`~BoundReference.varying_window` (a planned motion) is tabulated
    once over that window on the grid of multiples of Ts/2 (offsets equally spaced multiples of
    1/2); a read at a t on that grid is then two strided slice copies into the buffers, any other
    t evaluates the reference.
    """

    max_table_rows = 200_000
    """Largest table; longer motions are evaluated at every read."""

    def __init__(self, reference: BoundReference, Ts: float, offsets: np.ndarray,
                 Z: np.ndarray | None = None, V: np.ndarray | None = None) -> None:
        self.reference = reference
        raw = np.asarray(offsets, dtype=float).reshape(-1)
        self.offsets = Ts * raw
        n = self.offsets.size
        self.times = self.offsets.copy()
        self.Z = np.zeros((n, reference.maps.nz)) if Z is None else Z
        self.V = np.zeros((n, len(reference.maps.v_names))) if V is None else V
        self.constant = bool(reference.constant)
        self._lo, self._hi = (float(self.offsets.min()), float(self.offsets.max())) if n else (0.0, 0.0)
        self._t_last: float | None = None
        reference.fill(self.times, self.Z, self.V)
        self._table: tuple[np.ndarray, np.ndarray] | None = None
        self._build_table(float(Ts), raw)

    def _build_table(self, Ts: float, raw: np.ndarray) -> None:
        win = self.reference.varying_window() if not self.constant else None
        if win is None or raw.size == 0:
            return
        half = 2.0 * raw
        d = np.diff(half)
        # equally spaced multiples of 1/2 (as MPC horizons are): a read is one strided slice copy
        if not np.allclose(half, np.round(half), rtol=0.0, atol=1e-9) or (d.size and not np.all(d == d[0])):
            return
        h = 0.5 * Ts
        span = self._hi - self._lo
        j0 = math.floor((win[0] - span) / h) - 2
        j1 = math.ceil((win[1] + span) / h) + 2
        if j1 - j0 + 1 > self.max_table_rows:
            return
        grid = (j0 + np.arange(j1 - j0 + 1)) * h
        Zt = np.zeros((grid.size, self.Z.shape[1]))
        Vt = np.zeros((grid.size, self.V.shape[1]))
        self.reference.fill(grid, Zt, Vt)
        self._table = (Zt, Vt)
        self._h, self._j0 = h, j0
        self._stride = int(np.rint(d[0])) if d.size else 1
        self._n = raw.size
        self._last_row = grid.size - 1 - self._stride * (self._n - 1)

    def update(self, t: float) -> bool:
        """Read the reference at t + Ts * offsets; False when the buffers did not change.

        Nothing is read for a constant reference, nor while the reference is constant over
        ``[t_last + Ts offsets[0], t + Ts offsets[-1]]`` (a stepped setpoint between steps), t_last
        the time of the last read (t >= t_last; an earlier t, as after a reset, always reads).
        """
        if self.constant:
            return False
        last = self._t_last
        if last is not None and t >= last and self.reference.constant_on(last + self._lo, t + self._hi):
            self._t_last = t
            return False
        tab = self._table
        if tab is not None:
            jb = (t + self._lo) / self._h
            ji = round(jb)
            i0 = ji - self._j0
            if abs(jb - ji) < 1e-6 and 0 <= i0 <= self._last_row:
                rows = slice(i0, i0 + self._stride * (self._n - 1) + 1, self._stride)
                self.Z[:] = tab[0][rows]
                self.V[:] = tab[1][rows]
                self._t_last = t
                return True
        np.add(self.offsets, t, out=self.times)
        self.reference.fill(self.times, self.Z, self.V)
        self._t_last = t
        return True


class ReferenceStates:
    """x_ref = from_flat(z_ref, dbar) at many points, one FastFunction call per distinct point.

    A stepped setpoint has a handful of distinct (z_ref, dbar) points over a run, so after the
    first steps no map is evaluated; a planned trajectory's points are new every step (one call
    each). The memory is cleared when it holds more than ``capacity`` points.

    Parameters
    ----------
    maps : FlatnessMaps
        The maps (``from_flat`` may be a Newton rootfinder).
    p : numpy.ndarray
        Parameters, shape (n_p,).
    fast_mode : {"auto", "buffer", "compiled"}
        Evaluation path of from_flat.
    capacity : int
        Largest number of remembered points.
    """

    def __init__(self, maps: FlatnessMaps, p: np.ndarray, fast_mode: str = "auto", capacity: int = 256) -> None:
        from flatmpc.compiled.fast import FastFunction

        # a Newton rootfinder (nonlinear state map) cannot be generated to C: evaluate it in CasADi
        mode = "buffer" if maps.state_map_kind == "nonlinear" else fast_mode
        self._ff = FastFunction(maps.from_flat, mode=mode)  # type: ignore[arg-type]
        self._ff.arg["p"][:] = p
        self._nb = maps.n_dbar
        self._cache: dict[bytes, np.ndarray] = {}
        self.capacity = int(capacity)

    def fill(self, Z: np.ndarray, D: np.ndarray | None, out: np.ndarray) -> None:
        """x_ref of each row of Z (n, nz) with dbar the rows of D (n, n_dbar; None: zero) into out (n, nx)."""
        ff, cache, nb = self._ff, self._cache, self._nb
        if len(cache) > self.capacity:
            cache.clear()
        for i in range(Z.shape[0]):
            key = Z[i].tobytes() + (D[i].tobytes() if D is not None else b"")
            xi = cache.get(key)
            if xi is None:
                ff.arg["z"][:] = Z[i]
                if nb:
                    ff.arg["dbar"][:] = D[i] if D is not None else 0.0
                ff()
                xi = cache[key] = ff.res["x"].copy()
            out[i] = xi


class FunctionReference:
    """A reference given as a function of time: ``function(t) -> (z_ref (nz,), v_ref (nu,))``.

    For references the other classes do not cover (a sinusoid, a measured profile). The
    function is called once per time read (per controller step and horizon sample), so keep it
    cheap; its shapes are checked when it is bound (at t = 0) and at every call.

    Parameters
    ----------
    function : callable
        ``function(t [s]) -> (z_ref, v_ref)`` ordered as ``maps.z_names`` and ``maps.v_names``.
    """

    def __init__(self, function: Callable[[float], tuple[np.ndarray, np.ndarray]]) -> None:
        if not callable(function):
            raise ConfigurationError(
                f"FunctionReference: expected a callable t -> (z_ref, v_ref), received {type(function).__name__}."
            )
        self.function = function

    def bind(self, maps: FlatnessMaps) -> BoundReference:
        """The reference for these maps; calls the function at t = 0 to check its shapes."""
        bound = _BoundFunctionReference(self.function, maps)
        Z, V = np.zeros((1, maps.nz)), np.zeros((1, len(maps.v_names)))
        bound.fill(np.zeros(1), Z, V)
        return bound

    def __repr__(self) -> str:
        return f"FunctionReference({getattr(self.function, '__name__', 'function')})"


class _BoundFunctionReference(BoundReference):
    def __init__(self, function: Callable[[float], tuple[np.ndarray, np.ndarray]], maps: FlatnessMaps) -> None:
        self.function, self.maps = function, maps
        self._shapes = ((maps.nz,), (len(maps.v_names),))

    def fill(self, times: np.ndarray, Z: np.ndarray, V: np.ndarray) -> None:
        for i, t in enumerate(times):
            z, v = self.function(float(t))
            if np.shape(z) != self._shapes[0] or np.shape(v) != self._shapes[1]:
                raise DimensionError(
                    f"FunctionReference: reference({float(t):g}) returned shapes {np.shape(z)} and {np.shape(v)}; "
                    f"expected {self._shapes[0]} (z_ref, as {', '.join(self.maps.z_names)}) and {self._shapes[1]} "
                    f"(v_ref, as {', '.join(self.maps.v_names)})."
                )
            Z[i] = z
            V[i] = v

    def __repr__(self) -> str:
        return f"FunctionReference({getattr(self.function, '__name__', 'function')}) on {self.maps.system.name!r}"
