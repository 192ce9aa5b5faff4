"""Background compiles (flatmpc.compiled.deferred.concurrent_builds): FastFunctions of a block compile
at once, bind on first use or at the block's end with the same results, paths and fallback reasons
as without the block; an exception stops the compiles and leaves nothing behind."""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc import notes
from flatmpc.compiled import codegen, deferred
from flatmpc.compiled.deferred import concurrent_builds
from flatmpc.compiled.fast import FastFunction

needs_cc = pytest.mark.skipif(codegen.find_compiler()[0] is None, reason="no C compiler")


def _function(tag: int) -> ca.Function:
    x = ca.SX.sym("x", 3)
    y = ca.vertcat(ca.sin(x[0]) * x[1] + tag, ca.exp(-x[2] ** 2) + x[0] * x[2], ca.cos(x[1]) * tag)
    return ca.Function(f"deferred_fn_{tag}", [x], [y], ["x"], ["y"])


def _value(ff: FastFunction) -> np.ndarray:
    ff.arg["x"][:] = [0.3, -1.2, 0.7]
    ff()
    return ff.res["y"].copy()


def _reference(tag: int) -> np.ndarray:
    return np.asarray(_function(tag)(np.array([0.3, -1.2, 0.7]))).reshape(-1)


@pytest.fixture()
def fresh_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    if codegen.find_compiler()[0] is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("FLATMPC_FAST_MODE", raising=False)
    monkeypatch.delenv("FLATMPC_CC_TIMEOUT", raising=False)
    notes.forget()
    return tmp_path / "cache" / "compiled"


@pytest.fixture()
def logging_cc(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The real compiler behind a wrapper that sleeps 0.8 s and logs each call's start and end."""
    cc = codegen.find_compiler()[0]
    if cc is None:
        pytest.skip("no C compiler")
    log = tmp_path / "cc.log"
    wrapper = tmp_path / "logcc"
    wrapper.write_text(f'#!/bin/sh\nif [ "$1" = "--version" ]; then exec {cc[0]} --version; fi\n'
                       f'echo "start $(date +%s.%N)" >> {log}\nsleep 0.8\n{cc[0]} "$@"\nrc=$?\n'
                       f'echo "end $(date +%s.%N)" >> {log}\nexit $rc\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("CC", str(wrapper))
    monkeypatch.setenv("FLATMPC_CC_JOBS", "2")
    return log


def test_without_a_block_nothing_is_deferred(fresh_cache: Path) -> None:
    assert not deferred.active()
    ff = FastFunction(_function(1))
    assert ff._pending is None and ff.mode == "compiled"
    np.testing.assert_allclose(_value(ff), _reference(1), rtol=1e-14, atol=1e-14)


def test_block_defers_and_binds_with_the_same_results(fresh_cache: Path) -> None:
    with concurrent_builds():
        assert deferred.active()
        a, b = FastFunction(_function(2)), FastFunction(_function(3))
        assert a._pending is not None and b._pending is not None
        np.testing.assert_allclose(_value(a), _reference(2), rtol=1e-14, atol=1e-14)  # first call binds
        assert a._pending is None and a.mode == "compiled"
    assert not deferred.active()
    assert b._pending is None and b.mode == "compiled" and b.fallback_reason is None and b.library.is_file()
    np.testing.assert_allclose(_value(b), _reference(3), rtol=1e-14, atol=1e-14)
    sync = FastFunction(_function(3))  # cached now: bound at once, the same library
    assert sync.library == b.library and np.array_equal(_value(sync), _value(b))
    with concurrent_builds():
        c = FastFunction(_function(2))
        assert c._pending is None  # a cached build binds at once


def test_compiles_of_a_block_run_at_the_same_time(fresh_cache: Path, logging_cc: Path) -> None:
    t0 = time.perf_counter()
    with concurrent_builds():
        ffs = [FastFunction(_function(k)) for k in (4, 5)]
    wall = time.perf_counter() - t0
    for k, ff in zip((4, 5), ffs, strict=True):
        assert ff.mode == "compiled"
        np.testing.assert_allclose(_value(ff), _reference(k), rtol=1e-14, atol=1e-14)
    events = [line.split() for line in logging_cc.read_text().splitlines()]
    starts = sorted(float(t) for kind, t in events if kind == "start")
    ends = sorted(float(t) for kind, t in events if kind == "end")
    assert len(starts) == 2 and starts[1] < ends[0]  # the second started before the first ended
    assert wall < 2 * 0.8 + 5.0


def test_a_failed_background_build_falls_back_as_without_the_block(fresh_cache: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(codegen, "generate_source", lambda f: "#error not C\n")
    said: list[str] = []
    old = notes.set_sink(said.append)
    try:
        with concurrent_builds():
            ff = FastFunction(_function(6))
        sync = FastFunction(_function(6))
    finally:
        notes.set_sink(old)
    assert ff.mode == "buffer" and sync.mode == "buffer"
    assert ff.fallback_reason == sync.fallback_reason and "failed (exit" in ff.fallback_reason
    assert said and "compiled code unavailable" in said[0]
    np.testing.assert_allclose(_value(ff), _reference(6), rtol=1e-14, atol=1e-14)


def test_compiled_mode_stays_synchronous_in_a_block(fresh_cache: Path) -> None:
    with concurrent_builds():
        ff = FastFunction(_function(7), mode="compiled")
        assert ff._pending is None and ff.mode == "compiled"


def test_an_exception_stops_the_compiles_and_a_later_use_still_works(fresh_cache: Path, logging_cc: Path,
                                                                    tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="constructor failed"), concurrent_builds():
        ff = FastFunction(_function(8))
        time.sleep(0.3)  # the wrapper is sleeping before the real compiler
        raise RuntimeError("constructor failed")
    assert not list(fresh_cache.glob("build_*")) and not list(fresh_cache.glob("fn_*.so"))
    ps = subprocess.run(["ps", "-eo", "args="], capture_output=True, text=True).stdout
    assert str(tmp_path / "logcc") not in ps  # the wrapper (and the compiler) were stopped
    np.testing.assert_allclose(_value(ff), _reference(8), rtol=1e-14, atol=1e-14)  # compiled now, here
    assert ff.mode == "compiled" and len(list(fresh_cache.glob("fn_*.so"))) == 1


def test_decorator_nesting_and_other_threads(fresh_cache: Path) -> None:
    seen: dict[str, bool] = {}

    def other() -> None:
        seen["other_active"] = deferred.active()
        seen["other_pending"] = FastFunction(_function(9))._pending is not None

    @concurrent_builds()
    def build() -> FastFunction:
        with concurrent_builds():  # nested: its end binds nothing
            inner = FastFunction(_function(10))
        seen["inner_pending_after_nested_block"] = inner._pending is not None
        t = threading.Thread(target=other)
        t.start()
        t.join()
        return inner

    inner = build()
    assert seen == {"other_active": False, "other_pending": False, "inner_pending_after_nested_block": True}
    assert inner._pending is None and inner.mode == "compiled"
    np.testing.assert_allclose(_value(inner), _reference(10), rtol=1e-14, atol=1e-14)


def test_the_same_function_twice_in_flight_compiles_once(fresh_cache: Path) -> None:
    before = codegen.stats["compiled"]
    with concurrent_builds():
        a, b = FastFunction(_function(11)), FastFunction(_function(11))
    assert codegen.stats["compiled"] == before + 1 and a.library == b.library
    assert np.array_equal(_value(a), _value(b))


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="no fork")
def test_a_forked_child_compiles_a_pending_function_itself(fresh_cache: Path) -> None:
    """A child forked inside a block, while a compile runs in the parent's pool thread, does not wait for that
    thread (it does not exist in the child): the child builds (or loads) the library itself."""
    import os

    with concurrent_builds():
        ff = FastFunction(_function(12))
        assert ff._pending is not None
        pid = os.fork()
        if pid == 0:  # the child: evaluate, report through the exit code, never return into pytest
            ok = False
            try:
                ok = np.allclose(_value(ff), _reference(12), rtol=1e-14, atol=1e-14) and ff.mode == "compiled"
            except BaseException:  # any failure is the exit code
                ok = False
            finally:
                os._exit(0 if ok else 3)
        _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    np.testing.assert_allclose(_value(ff), _reference(12), rtol=1e-14, atol=1e-14)
