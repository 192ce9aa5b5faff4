"""Calling CasADi Functions on the hot path with preallocated buffers.

Call contract
-------------
``ff = FastFunction(f, mode="auto")`` allocates one float64 array per input and output, shaped
as ``f.size_in(i)`` / ``f.size_out(i)`` (column-major, as CasADi stores them; column vectors
become 1-D arrays of length n), and binds them
once. Per call::

    ff.arg["x"][:] = x        # write inputs in place (by name)
    ff()                      # evaluate; results land in ff.res[...]
    u = ff.res["u"]           # a view of the output buffer, overwritten by the next call

No CasADi objects are created per call. Modes:

``"buffer"``
    CasADi's own ``Function.buffer()`` evaluation (the SX virtual machine), no compiler needed;
    about 5 us for an RK4 step of the quarter car on this machine versus ~125 us for a call
    with numpy arguments.
``"compiled"``
    The Function generated to C, compiled once with the system's C compiler, cached on disk
    per Function and called through ctypes with the same buffers (see :mod:`flatmpc.compiled.codegen`).
``"auto"``
    ``"compiled"`` when a C compiler is available and the build succeeds (its generated C
    within the size cap ``FLATMPC_MAX_C_MB``, :mod:`flatmpc.compiled.size_cap`), else
    ``"buffer"`` (the reason is kept in ``ff.fallback_reason``). The environment variable
    ``FLATMPC_FAST_MODE`` (``auto``, ``buffer`` or ``compiled``) overrides ``"auto"`` only; an
    explicit ``mode`` argument always wins. ``FLATMPC_FAST_MODE=compiled`` makes a failed build an
    error, ``FLATMPC_FAST_MODE=buffer`` never invokes the compiler.

Inputs and outputs with sparse patterns are bound densely: the buffers always have the full
``size_in``/``size_out`` shape (structural zeros of an output stay 0, entries of an input outside
its pattern are ignored). ``ff()`` takes no arguments; its return value is unspecified. A
FastFunction is a ``functools.partial`` over the evaluator (so that ``ff()`` runs no Python
frame: about 0.4 us per call on top of the work in compiled mode); it is not picklable.
A compiled evaluator holds the GIL while it runs.

Inside :func:`flatmpc.compiled.deferred.concurrent_builds` (a constructor that builds several),
an ``"auto"`` FastFunction whose C is not cached yet returns while its compiler runs in the
background and binds on its first call (or read of ``mode``, ``library``, ``fallback_reason``),
at the latest when the block ends; after the first call it is the same object as above (its
``functools.partial`` state replaced in place, so the per-call cost is unchanged).

``FastFunction(f, mode, lazy=True)`` (``"auto"`` or ``"compiled"``) compiles nothing yet: ``ff.prepare()``
starts its build (in the background inside :func:`~flatmpc.compiled.deferred.concurrent_builds`, as
above); a call, or a read of ``mode``, ``library`` or ``fallback_reason``, before any ``prepare()``
binds it in ``"buffer"`` mode for good (no compiler on that path; ``fallback_reason`` says so). For a
Function that only some configurations evaluate often (a reference path beside a C kernel, which a
rare diagnosis may still call): never prepared, never compiled.
"""

from __future__ import annotations

import functools
import os
import threading
from pathlib import Path
from typing import Literal

import casadi as ca
import numpy as np

from flatmpc.errors import UnknownOptionError

__all__ = ["FastFunction", "FastMode", "effective_mode"]

FastMode = Literal["auto", "buffer", "compiled"]
_MODES = ("auto", "buffer", "compiled")
ENV_MODE = "FLATMPC_FAST_MODE"


def _dense(f: ca.Function) -> ca.Function:
    """``f`` itself when every input and output is dense, else a wrapper with dense ones."""
    if all(f.sparsity_in(i).is_dense() for i in range(f.n_in())) and all(
        f.sparsity_out(i).is_dense() for i in range(f.n_out())
    ):
        return f
    sym = ca.SX.sym if f.is_a("SXFunction") else ca.MX.sym
    ins = [sym(f.name_in(i), *f.size_in(i)) for i in range(f.n_in())]
    outs = [ca.densify(o) for o in f.call(ins)]
    return ca.Function(f.name(), ins, outs, f.name_in(), f.name_out())


def effective_mode(mode: FastMode) -> FastMode:
    """The mode a FastFunction built with ``mode`` uses before any build is tried: ``mode``, or for
    ``"auto"`` the environment's ``FLATMPC_FAST_MODE`` when set (module docstring).

    Raises
    ------
    UnknownOptionError
        ``mode`` or the environment variable is not one of the modes.
    """
    if mode not in _MODES:
        raise UnknownOptionError("FastFunction mode", str(mode), _MODES)
    if mode == "auto" and os.environ.get(ENV_MODE, "").strip():
        env = os.environ[ENV_MODE].strip()
        if env not in _MODES:
            raise UnknownOptionError(f"{ENV_MODE} value", env, _MODES, f"Set {ENV_MODE} to one of them or unset it.")
        return env  # type: ignore[return-value]
    return mode


def _unbound() -> None:  # the placeholder a pending FastFunction is created over (replaced at once)
    raise RuntimeError("FastFunction: not bound")


_LAZY = object()
"""``FastFunction._pending`` of a lazy FastFunction not prepared yet."""


def _evaluator(g: ca.Function, args: list[np.ndarray], ress: list[np.ndarray], ev: object,
               reason: str | None) -> tuple[object, tuple, tuple]:
    """``(func, fargs, (mode, fallback_reason, library, keep))``: the compiled evaluator ``ev``, or
    CasADi's buffer evaluation when ``ev`` is None."""
    if ev is not None:
        return ev.func, ev.args, ("compiled", reason, ev.library, ev)
    buf, bev = g.buffer()
    for i, a in enumerate(args):
        buf.set_arg(i, memoryview(a.reshape(-1, order="F")))
    for i, r in enumerate(ress):
        buf.set_res(i, memoryview(r.reshape(-1, order="F")))
    if isinstance(bev, functools.partial) and not bev.keywords:
        func, fargs = bev.func, bev.args
    else:
        func, fargs = bev, ()
    return func, fargs, ("buffer", reason, None, (buf, bev))  # keep: the buffers, pointers, slot alive


class FastFunction(functools.partial):
    """A CasADi Function bound to preallocated numpy buffers (see module docstring).

    Parameters
    ----------
    f : casadi.Function
        Function with named inputs and outputs.
    mode : {"auto", "buffer", "compiled"}
        Evaluation path; ``"compiled"`` raises :class:`~flatmpc.errors.ConfigurationError` when
        the C build is not possible (with ``lazy``, when it is built).
    lazy : bool
        Compile on :meth:`prepare` only; evaluated before it, in buffer mode (module docstring).

    Attributes
    ----------
    arg : dict of str to numpy.ndarray
        Input buffers by input name (write into them in place).
    res : dict of str to numpy.ndarray
        Output buffers by output name.
    mode : str
        The evaluation path actually used (``"buffer"`` or ``"compiled"``).
    fallback_reason : str or None
        Why ``"auto"`` ended in ``"buffer"`` (None when compiled, or when buffer was asked for).
    library : pathlib.Path or None
        The cached shared object in compiled mode.
    function : casadi.Function
        ``f``.
    """

    def __new__(cls, f: ca.Function, mode: FastMode = "auto", lazy: bool = False) -> FastFunction:
        mode = effective_mode(mode)
        g = _dense(f)
        arg: dict[str, np.ndarray] = {}
        res: dict[str, np.ndarray] = {}
        args = []
        for i in range(g.n_in()):
            a = np.zeros(g.size_in(i), dtype=float, order="F")
            arg[g.name_in(i)] = a.reshape(-1, order="F") if g.size_in(i)[1] == 1 else a
            args.append(a)
        ress = []
        for i in range(g.n_out()):
            r = np.zeros(g.size_out(i), dtype=float, order="F")
            res[g.name_out(i)] = r.reshape(-1, order="F") if g.size_out(i)[1] == 1 else r
            ress.append(r)

        self_args = (f, g, arg, res, args, ress)
        if lazy and mode in ("auto", "compiled"):
            self = super().__new__(cls, _unbound)
            self._setup(*self_args)
            self._pending, self._lazy_mode, self._lock = _LAZY, mode, threading.Lock()
            functools.partial.__setstate__(self, (self._bind_and_call, (), {}, self.__dict__))
            return self
        if mode == "auto" or mode == "compiled":
            from flatmpc.compiled import codegen, deferred

            if mode == "auto" and deferred.active():
                out = codegen.bind_compiled_later(g, args, ress)
                if isinstance(out, deferred.Pending):
                    self = super().__new__(cls, _unbound)
                    self._setup(*self_args)
                    self._pending = out
                    self._lock = threading.Lock()
                    functools.partial.__setstate__(self, (self._bind_and_call, (), {}, self.__dict__))
                    deferred.register(self._resolve)
                    return self
                ev, reason = out
            else:
                ev, reason = codegen.bind_compiled_reason(g, args, ress, required=(mode == "compiled"))
        else:
            ev, reason = None, None
        func, fargs, state = _evaluator(g, args, ress, ev, reason)
        self = super().__new__(cls, func, *fargs)
        self._setup(*self_args)
        self._mode, self._fallback_reason, self._library, self._keep = state
        self._pending = None
        return self

    def _setup(self, f: ca.Function, g: ca.Function, arg: dict, res: dict, args: list, ress: list) -> None:
        self.function = f
        self.arg, self.res = arg, res
        self._g, self._args, self._ress = g, args, ress

    def _resolve(self) -> None:
        """Bind a FastFunction whose compile ran in the background (:mod:`flatmpc.compiled.deferred`), or
        build a lazy one now."""
        if self._pending is None:
            return
        with self._lock:
            if self._pending is None:
                return
            if self._pending is _LAZY:
                ev, reason = None, "evaluated before prepare() (a lazy FastFunction): buffer mode"
            else:
                ev, reason = self._pending.result()
            self._bind(ev, reason)

    def _bind(self, ev: object, reason: str | None) -> None:
        func, fargs, state = _evaluator(self._g, self._args, self._ress, ev, reason)
        self._mode, self._fallback_reason, self._library, self._keep = state
        functools.partial.__setstate__(self, (func, tuple(fargs), {}, self.__dict__))
        self._pending = None

    def prepare(self) -> None:
        """Start a lazy FastFunction's build: in the background inside
        :func:`~flatmpc.compiled.deferred.concurrent_builds` (``mode="auto"``), else now. Nothing for one
        that is bound or building.

        Raises
        ------
        ConfigurationError
            ``mode="compiled"`` and the build is not possible.
        """
        if self._pending is not _LAZY:
            return
        from flatmpc.compiled import codegen, deferred

        with self._lock:
            if self._pending is not _LAZY:
                return
            if self._lazy_mode != "auto" or not deferred.active():
                self._bind(*codegen.bind_compiled_reason(self._g, self._args, self._ress,
                                                         required=(self._lazy_mode == "compiled")))
                return
            out = codegen.bind_compiled_later(self._g, self._args, self._ress)
            if isinstance(out, deferred.Pending):
                self._pending = out
                deferred.register(self._resolve)
                return
            self._bind(*out)

    def _bind_and_call(self) -> object:
        self._resolve()
        return self()

    @property
    def mode(self) -> str:
        """The evaluation path actually used (``"buffer"`` or ``"compiled"``)."""
        self._resolve()
        return self._mode

    @property
    def fallback_reason(self) -> str | None:
        """Why ``"auto"`` ended in ``"buffer"`` (None when compiled, or when buffer was asked for)."""
        self._resolve()
        return self._fallback_reason

    @property
    def library(self) -> Path | None:
        """The cached shared object in compiled mode."""
        self._resolve()
        return self._library

    def __init__(self, f: ca.Function, mode: FastMode = "auto", lazy: bool = False) -> None:
        """See :meth:`__new__` (all work happens there)."""

    def __repr__(self) -> str:
        return f"FastFunction({self.function.name()!r}, mode={self.mode!r})"

    def __reduce__(self) -> tuple:
        """Not picklable (raises TypeError)."""
        raise TypeError("a FastFunction holds raw buffer addresses and cannot be pickled; rebuild it.")
