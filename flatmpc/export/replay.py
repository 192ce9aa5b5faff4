"""Recording a closed-loop run of the Python controller and replaying it through the exported C.

Call contract
-------------
``rec, result = record(experiment, controller)`` simulates ``controller`` over the experiment
and records, per step k, what the controller received and returned::

    x        (n, nx)             measured state
    dbar     (n, n_dbar)         disturbance vector (the controller's n_dbar entries)
    preview  (n, Np * n_dbar)    previewed dbar, row-major (zero columns without preview)
    u, v     (n, nu)             the Python controller's input and auxiliary input
    status   (n,)                its StepStatus
    plan     (n, n_plan)         its whole plan (``record(..., plan=True)``: n_plan = Np * nu; else 0)
    ref      (n, n_ref)          with a plan and a reference that moves: the step's [Zref (Np nx); Vref (NU)]
                                 (the controller's reference buffer: z_ref at t + i Ts, v_ref at t + (i + 1/2) Ts)
    target   (n, nx + nu)        with those: the flat fallback law's target at the step's t, [z_ref(t); v_ref(t)]
                                 (:func:`flatmpc.export.fallback.fallback_target`; not in replay.bin)

``record_steps(controller, t, x, dbar, preview)`` records the controller stepped through given inputs
(open loop: a replay's inputs with a sensor dropout injected, say).
``write_replay(path, rec)`` / ``read_replay(path)`` store it as ``replay.bin`` (little-endian
float64; layout in the template ``flatmpc_replay.h``: version 1, 2 with the plans, 3 with the plans and
the references), the file the
C test and bench read.
``lib = ExportedLibrary(so_path, tag, dims, v_lo=..., v_hi=...)`` loads a built shared library
through ctypes; ``compare(lib, rec)`` replays the recording through it and returns the per-step
errors and what each step exercised: the QP path, the unconstrained path or the fallback, and
whether the C plan has a coordinate at a (finite) v bound (:class:`ReplayComparison`).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc.controllers.base import StepStatus
from flatmpc.errors import ConfigurationError, DimensionError

__all__ = ["ExportedLibrary", "Recording", "ReplayComparison", "compare", "read_replay", "record", "record_steps",
           "self_spread", "write_replay"]

_MAGIC, _VERSION, _VERSION_PLAN, _VERSION_REF = 7466.0, 1.0, 2.0, 3.0
_FALLBACK = int(StepStatus.FALLBACK)
"""The status of a step that applied the fallback (the C's ``<TAG>_FALLBACK`` equals it)."""


@dataclass(frozen=True)
class Recording:
    """Inputs and outputs of every step of one closed-loop run (module docstring for shapes)."""

    x: np.ndarray
    dbar: np.ndarray
    preview: np.ndarray
    u: np.ndarray
    v: np.ndarray
    status: np.ndarray
    plan: np.ndarray | None = None
    ref: np.ndarray | None = None
    target: np.ndarray | None = None

    @property
    def n_steps(self) -> int:
        """Number of recorded steps."""
        return int(self.x.shape[0])


class _Recorder:
    """Delegates to a controller and keeps a copy of every step's arguments and results."""

    def __init__(self, controller: Any, plan: bool = False) -> None:
        self._c = controller
        self.rows: list[tuple[np.ndarray, ...]] = []
        self._plan = None
        self._ref = None
        if plan:
            from flatmpc.controllers.mpc_df.extraction_rows import current_plan, current_reference, reference_moves

            self._plan = current_plan
            if reference_moves(controller):
                self._ref = current_reference

    def __getattr__(self, name: str) -> Any:
        return getattr(self._c, name)

    def reset(self) -> None:
        self.rows.clear()
        self._c.reset()

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        c = self._c
        u = c.step(t, x, dbar, preview)
        nb = c.n_dbar
        pv = np.asarray(preview, dtype=float)[:, :nb].reshape(-1) if c.n_preview and nb else np.zeros(0)
        row = (np.array(x, dtype=float), np.array(dbar[:nb], dtype=float), pv, np.array(u, dtype=float),
               np.array(c.last_v, dtype=float), np.array([int(c.last_status)], dtype=float))
        if self._plan is not None:
            row += (np.array(self._plan(c), dtype=float),)
        if self._ref is not None:
            from flatmpc.export.fallback import fallback_target

            row += (np.array(self._ref(c), dtype=float), fallback_target(c, t))
        self.rows.append(row)
        return u


def record(experiment: Any, controller: Any, plan: bool = False) -> tuple[Recording, Any]:
    """Simulate ``controller`` over ``experiment`` (an :class:`~flatmpc.experiment.Experiment`) and record it
    (with ``plan``: its whole plan per step too).

    Returns
    -------
    Recording, SimulationResult
    """
    rec = _Recorder(controller, plan)
    result = experiment.run(rec)
    return _recording(rec, plan), result


def record_steps(controller: Any, t: np.ndarray, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray,
                 plan: bool = True) -> Recording:
    """Reset ``controller`` and step it through given inputs (open loop, no plant), recorded as by :func:`record`.

    Parameters
    ----------
    t : numpy.ndarray, shape (n,)
        The steps' times [s].
    x, dbar : numpy.ndarray, shape (n, nx), (n, n_dbar)
        The measured states and disturbance vectors the controller receives.
    preview : numpy.ndarray, shape (n, Np, n_dbar) or (n, 0)
        The previewed dbar per step (as ``step`` takes it).
    """
    rec = _Recorder(controller, plan)
    rec.reset()
    for k in range(len(t)):
        rec.step(float(t[k]), np.asarray(x[k], dtype=float), np.asarray(dbar[k], dtype=float),
                 np.asarray(preview[k], dtype=float))
    return _recording(rec, plan)


def self_spread(controller: Any, rec: Recording, Ts: float, rel: float = 1e-15,
                base: Recording | None = None) -> tuple[float, float]:
    """How far a Python controller moves from itself when the measured states of ``rec`` are perturbed by
    ``rel`` (relative): ``(max over steps and inputs of |du| / max(1, |u|), max over the plans of |dV| /
    max(Dv, |V|))``, the metrics of :func:`flatmpc.export.rows.compare_rows`.

    Two correct steps whose sums differ by rounding (the exported C and the Python step) move apart by as much
    as this where the closed loop's QPs amplify rounding; the replay's tolerance takes it into account
    (:func:`flatmpc.cgen.render_rows.rows_tolerance`). ``base``: this controller's own recording of ``rec``'s
    inputs (``rec`` itself where ``controller`` recorded it), else stepped here first. Resets and steps
    ``controller`` (open loop on the recording's dbar and preview; t = k Ts [s]).
    """
    t = np.arange(rec.n_steps) * float(Ts)
    pv = rec.preview
    if int(getattr(controller, "n_preview", 0) or 0) and pv.size:  # recorded flat per step: (n, Np n_dbar)
        pv = pv.reshape(rec.n_steps, int(controller.n_preview), -1)
    if base is None:
        base = record_steps(controller, t, rec.x, rec.dbar, pv, plan=rec.plan is not None)
    again = record_steps(controller, t, rec.x * (1.0 + rel), rec.dbar, pv, plan=rec.plan is not None)
    su = float(np.max(np.abs(again.u - base.u) / np.maximum(1.0, np.abs(base.u)), initial=0.0))
    sp = 0.0
    if base.plan is not None:
        scale = np.maximum(np.asarray(controller.Dv, dtype=float)[None, :], np.abs(base.plan))
        sp = float(np.max(np.abs(again.plan - base.plan) / scale, initial=0.0))
    return su, sp


def _recording(rec: _Recorder, plan: bool) -> Recording:
    """The recorder's rows as a :class:`Recording`."""
    cols = list(zip(*rec.rows, strict=True))
    arrays = [np.vstack(col) if len(col) else np.zeros((0, 0)) for col in cols]
    live = rec._ref is not None
    return Recording(arrays[0], arrays[1], arrays[2], arrays[3], arrays[4], arrays[5].reshape(-1),
                     arrays[6] if plan else None, arrays[7] if live else None, arrays[8] if live else None)


def write_replay(path: str | Path, rec: Recording) -> Path:
    """Write ``rec`` as a replay file (module docstring); returns the path."""
    n, nx = rec.x.shape
    nb, npre, nu = rec.dbar.shape[1], rec.preview.shape[1], rec.u.shape[1]
    cols = [rec.x, rec.dbar, rec.preview, rec.u, rec.v, rec.status.reshape(-1, 1)]
    if rec.plan is None:
        head = np.array([_MAGIC, _VERSION, n, nx, nb, npre, nu, 0.0])
    elif rec.ref is None:
        head = np.array([_MAGIC, _VERSION_PLAN, n, nx, nb, npre, nu, rec.plan.shape[1]])
        cols.append(rec.plan)
    else:
        head = np.array([_MAGIC, _VERSION_REF, n, nx, nb, npre, nu, rec.plan.shape[1], rec.ref.shape[1]])
        cols += [rec.plan, rec.ref]
    body = np.hstack(cols)
    p = Path(path)
    np.concatenate([head, body.reshape(-1)]).astype("<f8").tofile(p)
    return p


def read_replay(path: str | Path) -> Recording:
    """Read a replay file written by :func:`write_replay`."""
    a = np.fromfile(Path(path), dtype="<f8")
    if a.size < 8 or a[0] != _MAGIC or a[1] not in (_VERSION, _VERSION_PLAN, _VERSION_REF):
        raise ConfigurationError(f"{path}: not a flatmpc replay file (version 1, 2 or 3); re-run flatmpc export.")
    n, nx, nb, npre, nu = (int(v) for v in a[2:7])
    n_plan = int(a[7]) if a[1] >= _VERSION_PLAN else 0
    n_head = 9 if a[1] == _VERSION_REF else 8
    n_ref = int(a[8]) if n_head == 9 and a.size > 8 else 0
    stride = nx + nb + npre + 2 * nu + 1 + n_plan + n_ref
    if a.size != n_head + n * stride:
        raise DimensionError(f"{path}: expected {n_head + n * stride} values, found {a.size}; the file is truncated.")
    b = a[n_head:].reshape(n, stride)
    o = np.cumsum([0, nx, nb, npre, nu, nu, 1, n_plan])
    return Recording(b[:, o[0]:o[1]], b[:, o[1]:o[2]], b[:, o[2]:o[3]], b[:, o[3]:o[4]], b[:, o[4]:o[5]], b[:, o[5]],
                     b[:, o[6]:o[7]] if n_plan else None, b[:, o[7]:] if n_ref else None)


class ExportedLibrary:
    """An exported controller's shared library (double precision) called through ctypes.

    Parameters
    ----------
    path : str or pathlib.Path
        The shared object (``make shared`` or :func:`flatmpc.export.build_shared`).
    tag : str
        The controller's C prefix (``ExportData.tag``).
    nx, nu, n_dbar, n_preview_values : int
        Dimensions (checked against the recording in :func:`compare`).
    v_lo, v_hi : numpy.ndarray, shape (Np * nu,), optional
        The unscaled bounds of the plan [unit(v)] (``ExportData.v_lo``, ``v_hi``): with them
        :func:`compare` counts the steps whose plan has a coordinate at a finite bound.
    """

    def __init__(self, path: str | Path, tag: str, nx: int, nu: int, n_dbar: int, n_preview_values: int, *,
                 v_lo: np.ndarray | None = None, v_hi: np.ndarray | None = None) -> None:
        self.lib = ctypes.CDLL(str(path))
        self.tag = tag
        self.nx, self.nu, self.n_dbar, self.n_preview_values = nx, nu, n_dbar, n_preview_values
        self.v_lo = None if v_lo is None else np.asarray(v_lo, dtype=float).reshape(-1)
        self.v_hi = None if v_hi is None else np.asarray(v_hi, dtype=float).reshape(-1)
        if self.v_lo is not None and self.v_hi is not None and (
                self.v_lo.size != self.v_hi.size or self.v_lo.size % nu):
            raise DimensionError(f"ExportedLibrary: v_lo, v_hi must both have Np * nu entries (nu = {nu}), received "
                                 f"{self.v_lo.size} and {self.v_hi.size}. Pass ExportData.v_lo and v_hi.")
        fn = self._fn
        fn("sizeof").restype = ctypes.c_ulong
        self._state = ctypes.create_string_buffer(int(fn("sizeof")()) + 16)
        self._ptr = ctypes.cast(self._state, ctypes.c_void_p)
        dp = ctypes.POINTER(ctypes.c_double)
        for name in ("init", "reset", "step", "qp_status", "qp_iterations", "qp_max_iter"):
            fn(name).restype = ctypes.c_int
        fn("init").argtypes = [ctypes.c_void_p]
        fn("reset").argtypes = [ctypes.c_void_p]
        fn("reset").restype = None
        fn("step").argtypes = [ctypes.c_void_p, dp, dp, dp, dp]
        fn("qp_status").argtypes = [ctypes.c_void_p]
        fn("qp_iterations").argtypes = [ctypes.c_void_p]
        fn("last_v").restype = dp
        fn("last_v").argtypes = [ctypes.c_void_p]
        fn("v_scale").restype = dp
        self._x = np.zeros(nx)
        self._d = np.zeros(max(n_dbar, 1))
        self._p = np.zeros(max(n_preview_values, 1))
        self._u = np.zeros(nu)
        self._args = [a.ctypes.data_as(dp) for a in (self._x, self._d, self._p, self._u)]
        fn("init")(self._ptr)

    def _fn(self, name: str) -> Any:
        return getattr(self.lib, f"{self.tag}_{name}")

    @property
    def v_scale(self) -> np.ndarray:
        """The v scale Dv of the first move [unit(v)]."""
        p = self._fn("v_scale")()
        return np.array([p[i] for i in range(self.nu)])

    @property
    def qp_max_iter(self) -> int:
        """The QP iteration limit compiled into the library."""
        return int(self._fn("qp_max_iter")())

    def reset(self) -> None:
        """``<tag>_reset``."""
        self._fn("reset")(self._ptr)

    def step(self, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
        """One ``<tag>_step``: returns (u, v, status, QP iterations (-1: no QP))."""
        self._x[:] = x
        self._d[: self.n_dbar] = dbar
        self._p[: self.n_preview_values] = np.asarray(preview).reshape(-1)
        status = int(self._fn("step")(self._ptr, *self._args))
        vp = self._fn("last_v")(self._ptr)
        v = np.array([vp[i] for i in range(self.nu)])
        qs = int(self._fn("qp_status")(self._ptr))
        it = int(self._fn("qp_iterations")(self._ptr)) if qs >= 0 else -1
        return self._u.copy(), v, status, it

    def last_plan(self) -> np.ndarray:
        """The whole plan of the last step, shape (Np * nu,) [unit(v)] (needs ``v_lo`` for its length)."""
        n = self.nu if self.v_lo is None else self.v_lo.size
        vp = self._fn("last_v")(self._ptr)
        return np.array([vp[i] for i in range(n)])


@dataclass(frozen=True)
class ReplayComparison:
    """Per-step differences between the exported C controller and the Python controller.

    Attributes
    ----------
    du : numpy.ndarray, shape (n, nu)
        ``u_C - u_py`` [unit(u)].
    dv : numpy.ndarray, shape (n, nu)
        ``v_C - v_py`` [unit(v)].
    status_C, status_py : numpy.ndarray, shape (n,)
    qp_iterations : numpy.ndarray, shape (n,)
        Newton steps of the C QP (-1 where the step solved no QP: the unconstrained path, or the
        fallback on non-finite data).
    v_scale : numpy.ndarray, shape (nu,)
    v_py : numpy.ndarray, shape (n, nu)
        The Python controller's v [unit(v)] (the scale where it is larger than v_scale: unbounded v).
    at_bound : numpy.ndarray of bool, shape (n,)
        Steps whose C plan has a coordinate at a finite v bound (within 1e-9 of the v scale;
        all False when the library was loaded without ``v_lo`` / ``v_hi``).
    """

    du: np.ndarray
    dv: np.ndarray
    status_C: np.ndarray
    status_py: np.ndarray
    qp_iterations: np.ndarray
    v_scale: np.ndarray
    v_py: np.ndarray
    at_bound: np.ndarray

    @property
    def max_abs_du(self) -> float:
        """max |u_C - u_py| over all steps and inputs [unit(u)]."""
        return float(np.max(np.abs(self.du), initial=0.0))

    @property
    def max_rel_dv(self) -> float:
        """max |v_C - v_py| / max(v_scale, |v_py|): relative to the bound, or to v itself where it is larger
        (an unbounded v, whose scale Dv is 1 / sqrt(H_jj), not a magnitude of v)."""
        ref = np.maximum(self.v_scale[None, :], np.abs(self.v_py))
        return float(np.max(np.abs(self.dv) / np.where(ref > 0, ref, 1.0), initial=0.0))

    @property
    def n_qp_steps(self) -> int:
        """Steps on which the C controller solved a QP."""
        return int(np.sum(self.qp_iterations >= 0))

    @property
    def n_steps(self) -> int:
        """Replayed steps."""
        return int(self.qp_iterations.shape[0])

    @property
    def n_fallback_steps(self) -> int:
        """Steps on which the C controller applied its fallback (a failed QP or non-finite data)."""
        return int(np.sum(self.status_C == _FALLBACK))

    @property
    def n_unconstrained_steps(self) -> int:
        """Steps that took the unconstrained path (no QP: the unconstrained plan was inside the box)."""
        return int(np.sum((self.qp_iterations < 0) & (self.status_C != _FALLBACK)))

    @property
    def n_active_bound_steps(self) -> int:
        """Steps whose plan has a coordinate at a finite v bound."""
        return int(np.sum(self.at_bound))

    def coverage(self) -> str:
        """One line: how many steps took each path and how many had an active bound."""
        return (f"{self.n_steps} steps: QP path on {self.n_qp_steps}, unconstrained path on "
                f"{self.n_unconstrained_steps}, fallback on {self.n_fallback_steps}; an active v bound on "
                f"{self.n_active_bound_steps}")


def compare(lib: Any, rec: Recording) -> Any:
    """Reset ``lib`` and step it through ``rec``; the differences to the recorded Python outputs.

    ``lib`` is what :func:`~flatmpc.export.load_library` returns: an :class:`ExportedLibrary` (the box-QP step,
    a :class:`ReplayComparison`) or a step with QP rows (:class:`~flatmpc.export.rows.RowsLibrary`: the comparison of
    :func:`~flatmpc.export.rows.compare_rows`, u and the whole plan per step).
    """
    from flatmpc.export.rows import RowsLibrary, compare_rows

    if isinstance(lib, RowsLibrary):
        return compare_rows(lib, rec)
    if (rec.x.shape[1], rec.u.shape[1], rec.dbar.shape[1], rec.preview.shape[1]) != (
        lib.nx, lib.nu, lib.n_dbar, lib.n_preview_values
    ):
        raise DimensionError(
            f"compare: the recording has nx, nu, n_dbar, preview = {rec.x.shape[1]}, {rec.u.shape[1]}, "
            f"{rec.dbar.shape[1]}, {rec.preview.shape[1]}; the library {lib.nx}, {lib.nu}, {lib.n_dbar}, "
            f"{lib.n_preview_values}. Replay the recording of the same export."
        )
    lib.reset()
    n = rec.n_steps
    du, dv = np.zeros((n, lib.nu)), np.zeros((n, lib.nu))
    st, it = np.zeros(n, dtype=int), np.zeros(n, dtype=int)
    at = np.zeros(n, dtype=bool)
    scale = lib.v_scale
    bounds = lib.v_lo is not None and lib.v_hi is not None
    if bounds:
        tol = 1e-9 * np.tile(scale, lib.v_lo.size // lib.nu)
        lo_f, hi_f = np.isfinite(lib.v_lo), np.isfinite(lib.v_hi)
    for k in range(n):
        u, v, st[k], it[k] = lib.step(rec.x[k], rec.dbar[k], rec.preview[k])
        du[k], dv[k] = u - rec.u[k], v - rec.v[k]
        if bounds:
            plan = lib.last_plan()
            at[k] = bool(np.any(lo_f & (plan <= lib.v_lo + tol)) or np.any(hi_f & (plan >= lib.v_hi - tol)))
    return ReplayComparison(du, dv, st, rec.status.astype(int), it, scale, np.asarray(rec.v[:n], dtype=float), at)
