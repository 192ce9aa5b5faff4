"""Compiles that run in the background while a constructor goes on: :func:`concurrent_builds`.

Call contract
-------------
``with concurrent_builds(): ...``, or ``@concurrent_builds()`` on a constructor: inside the block, on
this thread, a :class:`~flatmpc.compiled.fast.FastFunction` with ``mode="auto"`` whose shared
object is not in the cache yet generates its C at once (in this thread: CasADi is not called from
another one), starts the compiler in the background (up to
:func:`~flatmpc.compiled.toolchain.compile_jobs` compiles at once, in a thread pool) and returns.
It binds, waiting for its compile, on its first call or the first read of its ``mode``,
``library`` or ``fallback_reason``, and at the latest when the outermost block exits: nothing is
pending after the block, and every FastFunction ends with the evaluation path, ``note:`` lines and
fallback reason it would have had without the block (only their order may differ). The same shared
object asked for twice while in flight is compiled once.

A block left by an exception (KeyboardInterrupt included) stops the compiles still running (their
compilers are killed, nothing is committed) before the exception goes on; a FastFunction of the
block that is used afterwards compiles its C then, in the calling thread. An interrupt while a
FastFunction waits for its compile stops that compile too. ``mode="compiled"`` (whose failed build
is an error at construction), cached builds, :func:`~flatmpc.compiled.codegen.load_library` and
other threads stay synchronous (the library build's own compiles still run alongside the pending
ones).

``submit(key, build, finish) -> Pending`` (for :func:`~flatmpc.compiled.codegen.bind_compiled_later`):
``build()`` runs in the pool (it returns its outcome or raises); ``Pending.result()`` waits and
returns ``finish(outcome or the exception)`` in the calling thread, once (later calls return the
same value).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Any

from flatmpc.compiled import cache
from flatmpc.compiled.toolchain import compile_jobs

__all__ = ["Pending", "active", "concurrent_builds", "register", "submit"]

_local = threading.local()
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()
_INFLIGHT: dict[str, _Job] = {}


class _Job:
    """One background build: its future and the event that stops its compilers."""

    def __init__(self, key: str, build: Callable[[], Any]) -> None:
        self.key = key
        self.pid = os.getpid()
        self.stop = threading.Event()
        self._build = build
        self.future: Future = _pool().submit(self._run, build)

    def _run(self, build: Callable[[], Any]) -> Any:
        if self.stop.is_set():  # stopped while still queued
            raise cache.BuildCancelledError("the build was stopped")
        token = cache.CANCEL.set(self.stop)
        try:
            return build()
        finally:
            cache.CANCEL.reset(token)
            with _POOL_LOCK:
                if _INFLIGHT.get(self.key) is self:
                    del _INFLIGHT[self.key]

    def wait(self) -> Any:
        """The build's outcome, or the exception it raised (as a value); an interrupt here stops it.

        A build still queued behind others is taken out of the queue and run here and now (its
        waiter needs it first), and so is one of the parent's in a forked child (its thread is not here)."""
        if self.pid != os.getpid() or self.future.cancel():  # (a parent's future is not touched: its lock may be)
            self.pid = os.getpid()
            with _POOL_LOCK:
                if _INFLIGHT.get(self.key) is self:
                    del _INFLIGHT[self.key]
            try:
                outcome = self._build()
            except Exception as e:  # the build's own failure: for finish() to judge
                outcome = e
            self.future = Future()
            self.future.set_result(outcome)
            return outcome
        try:
            while True:
                try:
                    return self.future.result(timeout=0.05)
                except FutureTimeout:
                    continue
                except Exception as e:  # the build's own failure: for finish() to judge
                    return e
        except BaseException:
            self.cancel()
            raise

    def cancel(self) -> None:
        """Stop the compilers (the build raises :class:`~flatmpc.compiled.cache.BuildCancelledError`) and wait."""
        self.stop.set()
        if self.pid != os.getpid():
            return
        with contextlib.suppress(BaseException):
            self.future.exception(timeout=30)


class Pending:
    """A build in the background and what to do with its outcome (module docstring)."""

    def __init__(self, job: _Job, finish: Callable[[Any], Any]) -> None:
        self._job, self._finish = job, finish
        self._lock = threading.Lock()
        self._done = False
        self._value: Any = None

    def result(self) -> Any:
        """``finish(outcome)``, computed once, in the first caller's thread."""
        with self._lock:
            if not self._done:
                self._value = self._finish(self._job.wait())
                self._done = True
            return self._value


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=compile_jobs(), thread_name_prefix="flatmpc-cc")
        return _POOL


def _after_fork() -> None:  # the pool's threads do not exist in a forked child: its builds are not ours
    global _POOL
    _POOL = None
    _INFLIGHT.clear()
    _local.depth, _local.jobs, _local.resolvers = 0, [], []


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork)


def active() -> bool:
    """Whether this thread is inside a :func:`concurrent_builds` block."""
    return getattr(_local, "depth", 0) > 0


def submit(key: str, build: Callable[[], Any], finish: Callable[[Any], Any]) -> Pending:
    """Start ``build`` in the background (or join the one in flight for ``key``); see the module docstring."""
    with _POOL_LOCK:
        job = _INFLIGHT.get(key)
    if job is None or job.stop.is_set():
        job = _Job(key, build)
        with _POOL_LOCK:
            _INFLIGHT[key] = job
    if active():
        _local.jobs.append(job)
    return Pending(job, finish)


def register(resolve: Callable[[], object]) -> None:
    """Call ``resolve`` (a pending FastFunction's binding) when the outermost block exits normally."""
    _local.resolvers.append(resolve)


@contextlib.contextmanager
def concurrent_builds() -> Iterator[None]:
    """The block in which FastFunction compiles run in the background (module docstring)."""
    if active():
        _local.depth += 1
        try:
            yield
        finally:
            _local.depth -= 1
        return
    _local.depth, _local.jobs, _local.resolvers = 1, [], []
    try:
        yield
        while _local.resolvers:  # a binding may start another build; bind until none is left
            _local.resolvers.pop(0)()
        for job in _local.jobs:
            job.wait()
    except BaseException:
        for job in _local.jobs:
            job.stop.set()
        for job in _local.jobs:
            job.cancel()
        raise
    finally:
        _local.depth, _local.jobs, _local.resolvers = 0, [], []
