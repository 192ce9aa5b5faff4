"""Fault injection, compiled layer: damaged cache entries, a hanging / killed / interrupted compiler.

Each case checks the outcome the user sees (the run completes on a rebuilt library, or falls
back to the buffer mode with the reason) and what is left on disk (no ``build_*`` folder, no
compiler process).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc.compiled import cache, codegen
from flatmpc.compiled.fast import FastFunction
from flatmpc.errors import ConfigurationError

needs_cc = pytest.mark.skipif(codegen.find_compiler()[0] is None, reason="no C compiler")
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux-only")


def _function(tag: float) -> ca.Function:
    """A small SX Function with a nonlinear body; ``tag`` changes the source (a separate cache entry)."""
    x = ca.SX.sym("x", 3)
    y = ca.vertcat(ca.sin(x[0]) * x[1] + tag, ca.exp(-x[2] ** 2) + x[0] * x[2])
    return ca.Function(f"fault_fn_{int(tag * 1000)}", [x], [y], ["x"], ["y"])


def _check_values(ff: FastFunction, tag: float) -> None:
    ff.arg["x"][:] = [0.3, -1.2, 0.7]
    ff()
    ref = np.asarray(_function(tag)(np.array([0.3, -1.2, 0.7]))).reshape(-1)
    np.testing.assert_allclose(ff.res["y"], ref, rtol=1e-14, atol=1e-14)


@pytest.fixture()
def fresh_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("FLATMPC_FAST_MODE", raising=False)
    monkeypatch.delenv("FLATMPC_CC_TIMEOUT", raising=False)
    return tmp_path / "cache" / "compiled"


@pytest.fixture()
def slow_cc(tmp_path: Path) -> Path:
    """A fake compiler: answers --version, otherwise starts a long child (like cc1) and waits."""
    cc = tmp_path / "slowcc"
    cc.write_text(f'#!/bin/sh\nif [ "$1" = "--version" ]; then echo slowcc-{tmp_path.name}; exit 0; fi\n'
                  f"sh -c 'sleep 300; true' slowchild-{tmp_path.name} &\nwait\n")
    cc.chmod(0o755)
    return cc


def _sleepers(tmp_path: Path) -> list[int]:
    """Pids of processes still running our fake compiler or its child (their arguments name tmp_path)."""
    out = subprocess.run(["ps", "-eo", "pid=,args="], capture_output=True, text=True).stdout
    return [int(line.split()[0]) for line in out.splitlines()
            if tmp_path.name in line and "ps -eo" not in line]


@needs_cc
@pytest.mark.parametrize("damage", ["truncate_half", "zero_length", "garbage", "manifest_missing", "manifest_garbage"])
def test_damaged_cache_entry_is_rebuilt(fresh_cache: Path, damage: str) -> None:
    tag = 0.125 + len(damage) / 1000
    # build the entry without loading it here (as an earlier process would have): damaging a
    # library mapped into this very process would kill it, whatever the loader checks
    compiler, identity = codegen.find_compiler()
    so, cached = codegen._build(codegen.generate_source(_function(tag)), compiler, identity)  # dense: as FastFunction
    assert not cached
    good = so.read_bytes()
    manifest = so.with_suffix(".json")
    assert manifest.is_file()
    # damage the entry behind the loader's back, as a crash or a full disk would
    if damage == "truncate_half":
        os.truncate(so, len(good) // 2)
    elif damage == "zero_length":
        so.write_bytes(b"")
    elif damage == "garbage":
        so.write_bytes(b"\x7fELF this is not a shared object" * 40)
    elif damage == "manifest_missing":
        manifest.unlink()
    else:
        manifest.write_text("{not json")
    codegen.stats["rebuilt"] = 0
    cache._VERIFIED.clear()  # a new process would not remember the earlier verification
    ff = FastFunction(_function(tag), mode="auto")
    assert ff.mode == "compiled", ff.fallback_reason
    assert codegen.stats["rebuilt"] == 1 and str(so) in (codegen.last_rebuild or "")
    assert Path(ff.library).stat().st_size == len(good)
    _check_values(ff, tag)
    assert not list(fresh_cache.glob("build_*"))


@pytest.mark.slow
@needs_cc
def test_truncated_cache_does_not_crash_a_new_process(tmp_path: Path) -> None:
    """The reproduction of the issue: every .so truncated to half, then a CLI run (was SIGBUS, exit 135)."""
    env = {**os.environ, "FLATMPC_CACHE_DIR": str(tmp_path / "c")}
    env.pop("FLATMPC_FAST_MODE", None)
    cmd = [sys.executable, "-m", "flatmpc", "simulate", "--controller", "passive", "--duration", "0.05"]
    first = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    libs = list((tmp_path / "c" / "compiled").glob("*.so"))
    assert libs
    for so in libs:
        os.truncate(so, so.stat().st_size // 2)
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "Traceback" not in again.stderr
    for so in libs:  # rebuilt to full size and verified again
        assert cache.CacheEntry(so.parent, so.stem[3:]).verify() is None


@pytest.mark.parametrize("value", ["-1", "abc", "inf"])
def test_bad_compiler_timeout_setting(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    monkeypatch.setenv("FLATMPC_CC_TIMEOUT", value)
    with pytest.raises(ConfigurationError, match="FLATMPC_CC_TIMEOUT"):
        cache.compiler_timeout()


@pytest.mark.slow
@linux_only
def test_compiler_timeout_falls_back_and_cleans_up(
    fresh_cache: Path, slow_cc: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("CC", str(slow_cc))
    monkeypatch.setenv("FLATMPC_CC_TIMEOUT", "1.5")
    t0 = time.perf_counter()
    ff = FastFunction(_function(0.5), mode="auto")
    assert time.perf_counter() - t0 < 30
    assert ff.mode == "buffer" and "longer than 1.5 s" in (ff.fallback_reason or "")
    _check_values(ff, 0.5)
    assert not list(fresh_cache.glob("build_*"))
    assert _sleepers(tmp_path) == []
    with pytest.raises(ConfigurationError, match=r"longer than 1\.5 s"):
        FastFunction(_function(0.5), mode="compiled")


@linux_only
def test_keyboard_interrupt_during_a_build_stops_the_compiler(
    fresh_cache: Path, slow_cc: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("CC", str(slow_cc))

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGALRM, interrupt)
    try:
        signal.setitimer(signal.ITIMER_REAL, 1.0)
        with pytest.raises(KeyboardInterrupt):
            FastFunction(_function(0.75), mode="auto")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert not list(fresh_cache.glob("build_*"))
    assert not list(fresh_cache.glob("*.so"))
    deadline = time.time() + 10
    while _sleepers(tmp_path) and time.time() < deadline:
        time.sleep(0.1)
    assert _sleepers(tmp_path) == []


@linux_only
def test_killed_parent_takes_the_compiler_and_its_folder_with_it(slow_cc: Path, tmp_path: Path) -> None:
    env = {**os.environ, "FLATMPC_CACHE_DIR": str(tmp_path / "cache"), "CC": str(slow_cc)}
    env.pop("FLATMPC_FAST_MODE", None)
    code = (
        "import casadi as ca\n"
        "from flatmpc.compiled.fast import FastFunction\n"
        "x = ca.SX.sym('x')\n"
        "FastFunction(ca.Function('killed_fn', [x], [ca.sin(x)], ['x'], ['y']), mode='compiled')\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], env=env)
    root = tmp_path / "cache" / "compiled"
    deadline = time.time() + 120
    while not _sleepers(tmp_path) and time.time() < deadline:
        time.sleep(0.2)
    assert _sleepers(tmp_path), "the fake compiler never started"
    assert list(root.glob("build_*"))
    parent.kill()  # SIGKILL: no Python cleanup runs in the parent
    parent.wait()
    deadline = time.time() + 15
    while (_sleepers(tmp_path) or list(root.glob("build_*"))) and time.time() < deadline:
        time.sleep(0.2)
    assert _sleepers(tmp_path) == []
    assert not list(root.glob("build_*"))


def test_stale_build_folders_of_dead_processes_are_swept(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"build_{dead.pid}_abc"
    stale.mkdir()
    (stale / "fn.c").write_text("int x;")
    mine = tmp_path / f"build_{os.getpid()}_xyz"
    mine.mkdir()
    unrelated = tmp_path / "build_notes"
    unrelated.mkdir()
    assert cache.sweep_stale_builds(tmp_path) == [stale]
    assert not stale.exists() and mine.is_dir() and unrelated.is_dir()
