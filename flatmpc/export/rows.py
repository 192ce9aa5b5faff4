"""The exported step with QP rows through ctypes, and its replay against the Python controller's recording.

Call contract
-------------
``lib = RowsLibrary(so_path, data)`` loads a built shared library of a rows export
(:func:`flatmpc.export.build.build_shared`; ``data`` its :class:`~flatmpc.cgen.data.RowsExportData`, or
:class:`~flatmpc.cgen.data.NonlinearExportData` for a nonlinear state map: the same API)
and initializes one controller state (``<tag>_init``; ``close()`` or garbage collection frees it).
``u, plan, status, solves = lib.step(x, dbar, preview)`` is one ``<tag>_step`` (copies);
``lib.set_reference(ref)`` (a reference that moves: ``[z_ref (Np nx); v_ref (NU)]``, before the step);
``lib.set_fallback_target(target)`` (``[z_ref(t); v_ref(t)]``, the flat fallback law's target);
``lib.fallback_path`` and ``lib.u_fix`` (the last step's fallback plan and input fix, the header's
``<TAG>_FB_*`` and ``<TAG>_U_*`` codes); ``lib.reset()``. ``cmp = compare_rows(lib, rec)`` resets it and replays a
:class:`~flatmpc.export.replay.Recording` (recorded with ``plan=True``), returning the per-step
differences of u and of the whole plan (:class:`RowsReplayComparison`).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError

__all__ = ["RowsLibrary", "RowsReplayComparison", "compare_rows"]


class RowsLibrary:
    """One controller state of an exported step with rows, called through ctypes (module docstring)."""

    def __init__(self, path: str | Path, data: Any) -> None:
        self.lib = ctypes.CDLL(str(path))
        self.tag = data.tag
        self.nx, self.nu, self.n_dbar, self.NU = data.nx, data.nu, data.n_dbar, data.NU
        self.n_preview_values = data.Np * data.n_dbar if data.preview else 0
        self.n_ref = int(data.sizes.get("n_ref", 0))
        """Entries of the run-time reference (``<tag>_set_reference``; 0 without)."""
        self._nz_ref = data.Np * data.nx
        dp, vp = ctypes.POINTER(ctypes.c_double), ctypes.c_void_p
        fn = self._fn
        fn("sizeof").restype = ctypes.c_ulong
        self._state = ctypes.create_string_buffer(int(fn("sizeof")()) + 16)
        self._ptr = ctypes.cast(self._state, vp)
        for name in ("init", "step", "qp_flag", "qp_solves", "hold_update", "fallback_path", "u_fix"):
            fn(name).restype = ctypes.c_int
        for name in ("init", "reset", "free", "qp_flag", "qp_solves", "hold_update", "last_plan", "fallback_path",
                     "u_fix"):
            fn(name).argtypes = [vp]
        fn("set_fallback_target").argtypes = [vp, dp, dp]
        fn("set_fallback_target").restype = None
        self._target = np.zeros(self.nx + self.nu)
        fn("reset").restype = None
        fn("free").restype = None
        fn("step").argtypes = [vp, dp, dp, dp, dp]
        fn("last_plan").restype = dp
        fn("v_scale").restype = dp
        self._x, self._d = np.zeros(self.nx), np.zeros(max(self.n_dbar, 1))
        self._p, self._u = np.zeros(max(self.n_preview_values, 1)), np.zeros(self.nu)
        self._args = [a.ctypes.data_as(dp) for a in (self._x, self._d, self._p, self._u)]
        self._ref = np.zeros(max(self.n_ref, 1))
        if self.n_ref:
            fn("set_reference").argtypes = [vp, dp, dp]
            fn("set_reference").restype = None
            self._ref_args = [self._ref.ctypes.data_as(dp),
                              self._ref[self._nz_ref:].ctypes.data_as(dp) if self.n_ref > self._nz_ref else None]
        if fn("init")(self._ptr) != 0:
            raise ConfigurationError(f"{self.tag}_init failed (out of memory, or DAQP's setup on the constructed QP).")
        self._open = True
        sc = fn("v_scale")()
        self.v_scale = np.array([sc[i] for i in range(self.NU)])
        """The plan's scale Dv (Np * nu,) [unit(v)]."""

    def _fn(self, name: str) -> Any:
        return getattr(self.lib, f"{self.tag}_{name}")

    def reset(self) -> None:
        """``<tag>_reset``."""
        self._fn("reset")(self._ptr)

    def set_reference(self, ref: np.ndarray) -> None:
        """``<tag>_set_reference`` with ``ref = [z_ref (Np nx); v_ref (NU)]`` (a recording's ``ref`` row)."""
        if not self.n_ref:
            raise ConfigurationError(f"{self.tag} has no run-time reference (its reference is constant, or none).")
        self._ref[:] = np.asarray(ref, dtype=float).reshape(-1)
        self._fn("set_reference")(self._ptr, *self._ref_args)

    def set_fallback_target(self, target: np.ndarray) -> None:
        """``<tag>_set_fallback_target`` with ``target = [z_ref(t) (nx); v_ref(t) (nu)]`` (a recording's
        ``target`` row)."""
        self._target[:] = np.asarray(target, dtype=float).reshape(-1)
        dp = ctypes.POINTER(ctypes.c_double)
        self._fn("set_fallback_target")(self._ptr, self._target.ctypes.data_as(dp),
                                        self._target[self.nx:].ctypes.data_as(dp))

    @property
    def fallback_path(self) -> int:
        """The last step's fallback plan: 0 none, 1 the shifted previous plan, 2 the flat chain's LQR law."""
        return int(self._fn("fallback_path")(self._ptr))

    @property
    def u_fix(self) -> int:
        """What replaced the last step's u (bits): 1 not finite, 2 a singular decoupling, 4 the plant's LQR law."""
        return int(self._fn("u_fix")(self._ptr))

    def step(self, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
        """One ``<tag>_step``: (u, plan, status, QP solves), copies."""
        self._x[:] = x
        self._d[: self.n_dbar] = dbar
        self._p[: self.n_preview_values] = np.asarray(preview).reshape(-1)
        status = int(self._fn("step")(self._ptr, *self._args))
        p = self._fn("last_plan")(self._ptr)
        plan = np.ctypeslib.as_array(p, shape=(self.NU,)).copy()
        return self._u.copy(), plan, status, int(self._fn("qp_solves")(self._ptr))

    @property
    def hold_update(self) -> bool:
        """Whether the last step re-discretized the hold and re-condensed."""
        return bool(self._fn("hold_update")(self._ptr))

    def close(self) -> None:
        """``<tag>_free`` (idempotent)."""
        if getattr(self, "_open", False):
            self._fn("free")(self._ptr)
            self._open = False

    def __del__(self) -> None:
        self.close()


@dataclass(frozen=True)
class RowsReplayComparison:
    """Per-step differences between the exported C step with rows and the Python controller.

    Attributes
    ----------
    du : numpy.ndarray, shape (n, nu)
        ``u_C - u_py`` [unit(u)].
    rel_u : numpy.ndarray, shape (n,)
        max over the inputs of ``|u_C - u_py| / max(1, |u_py|)``.
    rel_plan : numpy.ndarray, shape (n,)
        max over the plan of ``|V_C - V_py| / max(Dv, |V_py|)``.
    status_C, status_py : numpy.ndarray, shape (n,)
    solves : numpy.ndarray, shape (n,)
        The C step's QP solves.
    fallback_path, u_fix : numpy.ndarray of int, shape (n,)
        Per step, the C's fallback plan (0 none, 1 shifted, 2 the flat LQR law) and its input fix (bits: 1 not
        finite, 2 singular, 4 the plant's LQR law, 8 inputs the plan's v asks beyond their limits on the limit
        in v's direction).
    hold_updates : numpy.ndarray of bool, shape (n,)
        Steps on which the C re-discretized the hold and re-condensed.
    """

    du: np.ndarray
    rel_u: np.ndarray
    rel_plan: np.ndarray
    status_C: np.ndarray
    status_py: np.ndarray
    solves: np.ndarray
    hold_updates: np.ndarray
    fallback_path: np.ndarray
    u_fix: np.ndarray

    @property
    def max_rel_u(self) -> float:
        """The largest :attr:`rel_u`."""
        return float(np.max(self.rel_u, initial=0.0))

    @property
    def max_rel_plan(self) -> float:
        """The largest :attr:`rel_plan`."""
        return float(np.max(self.rel_plan, initial=0.0))

    @property
    def n_status_mismatches(self) -> int:
        """Steps whose C status differs from the Python controller's."""
        return int(np.sum(self.status_C != self.status_py))

    def coverage(self) -> str:
        """One line: steps, QP solves, re-discretizations, recoveries, fallbacks by plan, the inputs replaced."""
        most = int(self.solves.max(initial=0))
        fp, uf = self.fallback_path, self.u_fix
        return (f"{self.du.shape[0]} steps: {int(self.solves.sum())} QP solves (at most {most} per step)"
                f", the hold re-discretized on {int(self.hold_updates.sum())}, all-soft recovery on "
                f"{int(np.sum(self.status_C == 1))}, fallback on {int(np.sum(self.status_C == 2))} (shifted plan "
                f"{int(np.sum(fp == 1))}, flat LQR law {int(np.sum(fp == 2))}), u replaced on "
                f"{int(np.sum(uf != 0))} (non-finite {int(np.sum(uf & 1 != 0))}, singular {int(np.sum(uf & 2 != 0))}"
                f", by the plant's LQR law {int(np.sum(uf & 4 != 0))}, at the limit in v's direction "
                f"{int(np.sum(uf & 8 != 0))})")


def compare_rows(lib: RowsLibrary, rec: Any) -> RowsReplayComparison:
    """Reset ``lib`` and step it through ``rec``; the differences to the recorded Python outputs."""
    if rec.plan is None:
        raise ConfigurationError("compare_rows: the recording has no plans; record with record(..., plan=True).")
    if (rec.x.shape[1], rec.u.shape[1], rec.dbar.shape[1], rec.preview.shape[1], rec.plan.shape[1]) != (
            lib.nx, lib.nu, lib.n_dbar, lib.n_preview_values, lib.NU):
        raise DimensionError(
            f"compare_rows: the recording has nx, nu, n_dbar, preview, plan = {rec.x.shape[1]}, {rec.u.shape[1]}, "
            f"{rec.dbar.shape[1]}, {rec.preview.shape[1]}, {rec.plan.shape[1]}; the library {lib.nx}, {lib.nu}, "
            f"{lib.n_dbar}, {lib.n_preview_values}, {lib.NU}. Replay the recording of the same export.")
    n_ref = 0 if rec.ref is None else rec.ref.shape[1]
    if n_ref != lib.n_ref:
        raise DimensionError(f"compare_rows: the recording has {n_ref} reference entries per step, the library "
                             f"{lib.n_ref}. Replay the recording of the same export.")
    lib.reset()
    n = rec.n_steps
    du, ru, rp = np.zeros((n, lib.nu)), np.zeros(n), np.zeros(n)
    st, so, hu = np.zeros(n, dtype=int), np.zeros(n, dtype=int), np.zeros(n, dtype=bool)
    fp, uf = np.zeros(n, dtype=int), np.zeros(n, dtype=int)
    target = getattr(rec, "target", None)
    for k in range(n):
        if n_ref:
            lib.set_reference(rec.ref[k])
        if target is not None:
            lib.set_fallback_target(target[k])
        u, plan, st[k], so[k] = lib.step(rec.x[k], rec.dbar[k], rec.preview[k])
        hu[k] = lib.hold_update
        fp[k], uf[k] = lib.fallback_path, lib.u_fix
        du[k] = u - rec.u[k]
        ru[k] = np.max(np.abs(du[k]) / np.maximum(1.0, np.abs(rec.u[k])))
        rp[k] = np.max(np.abs(plan - rec.plan[k]) / np.maximum(lib.v_scale, np.abs(rec.plan[k])))
    return RowsReplayComparison(du, ru, rp, st, rec.status.astype(int), so, hu, fp, uf)
