"""A build the compiler timeout stopped is not started again at the same timeout.

Without the record, every later process (each ``flatmpc simulate`` of the same model) ran the
compiler for the whole ``$FLATMPC_CC_TIMEOUT`` again (600 s by default) before it fell back to the
same Python step. A fake compiler that never finishes counts how often it is started.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import casadi as ca
import pytest

from flatmpc.compiled import codegen
from flatmpc.compiled.fast import FastFunction

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the fake compiler is a sh script")


def _function() -> ca.Function:
    x = ca.SX.sym("x", 2)
    return ca.Function("trial6_timeout_fn", [x], [ca.vertcat(ca.sin(x[0]) * x[1], ca.exp(x[1]))], ["x"], ["y"])


@pytest.fixture()
def hanging_cc(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """CC that answers --version and otherwise logs its start and hangs; its log; a fresh cache."""
    log = tmp_path / "starts.log"
    cc = tmp_path / "hangcc"
    cc.write_text(f'#!/bin/sh\nif [ "$1" = "--version" ]; then echo hangcc-{tmp_path.name}; exit 0; fi\n'
                  f"echo start >> {log}\nsh -c 'sleep 300; true' hangchild-{tmp_path.name} &\nwait\n")
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("FLATMPC_FAST_MODE", raising=False)
    return cc, log


def _starts(log: Path) -> int:
    return len(log.read_text().splitlines()) if log.exists() else 0


@linux_only
def test_a_timed_out_build_is_not_retried_at_the_same_timeout(
    hanging_cc: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    _, log = hanging_cc
    monkeypatch.setenv("FLATMPC_CC_TIMEOUT", "0.5")
    first = FastFunction(_function(), mode="auto")
    assert first.mode == "buffer" and "longer than 0.5 s" in (first.fallback_reason or "")
    assert _starts(log) == 1

    t0 = time.perf_counter()
    again = FastFunction(_function(), mode="auto")
    assert time.perf_counter() - t0 < 0.4                      # no compiler run, no timeout waited
    assert _starts(log) == 1
    reason = again.fallback_reason or ""
    assert again.mode == "buffer" and "earlier run" in reason and "FLATMPC_CC_TIMEOUT above 0.5" in reason

    monkeypatch.setenv("FLATMPC_CC_TIMEOUT", "0.3")           # a shorter timeout would time out too
    FastFunction(_function(), mode="auto")
    assert _starts(log) == 1

    monkeypatch.setenv("FLATMPC_CC_TIMEOUT", "1")             # a longer one tries again
    retried = FastFunction(_function(), mode="auto")
    assert _starts(log) == 2 and "longer than 1 s" in (retried.fallback_reason or "")
    assert "earlier run" not in (retried.fallback_reason or "")


@pytest.mark.skipif(codegen.find_compiler()[0] is None, reason="no C compiler")
def test_a_successful_build_clears_the_record(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("FLATMPC_FAST_MODE", raising=False)
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("FLATMPC_CC_TIMEOUT", "600")
    f = _function()
    source, _compiler, identity, _what = codegen._prepare(f)
    root = tmp_path / "cache" / "compiled"
    root.mkdir(parents=True)
    marker = codegen._timeout_marker(root, codegen._cache_key(source, identity))
    marker.write_text("0.5\n")                                 # stopped at 0.5 s once; 600 s now: built
    ff = FastFunction(f, mode="compiled")
    assert ff.mode == "compiled"
    assert not marker.exists()
