"""A compile estimated over a second says so first (one ``note:`` line on stderr: what is built, the
estimate, the cache folder); a cached build says nothing, and a caller's sink silences it."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import flatmpc.compiled.codegen as codegen
from flatmpc import notes


def _function(name: str) -> tuple[ca.Function, list[np.ndarray], list[np.ndarray]]:
    x = ca.SX.sym("x", 3)
    f = ca.Function(name, [x], [ca.sin(x) * ca.exp(x[0])], ["x"], ["y"])
    return f, [np.zeros(3)], [np.zeros(3)]


@pytest.fixture()
def fresh_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    if codegen.find_compiler()[0] is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path))
    notes.forget()
    return tmp_path


def test_estimate_grows_with_the_source() -> None:
    assert codegen.compile_estimate(7_000) < 0.5 < codegen.NOTE_COMPILE_S < codegen.compile_estimate(330_000) < 20


def test_a_long_compile_is_announced_once_and_a_cached_one_not(fresh_cache: Path, monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(codegen, "NOTE_COMPILE_S", 0.0)  # this tiny Function as if it took long
    f, args, ress = _function("note_probe_a")
    ev = codegen.bind_compiled(f, args, ress, True)
    assert ev is not None and not ev.from_cache
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and out == "", err
    assert lines[0].startswith("note: compiling CasADi Function 'note_probe_a' (")
    assert "kB of C, about " in lines[0] and str(fresh_cache / "compiled") in lines[0]
    notes.forget()
    again = codegen.bind_compiled(f, args, ress, True)
    assert again is not None and again.from_cache
    assert capsys.readouterr().err == ""  # cached: nothing


def test_a_short_compile_and_a_quiet_caller_say_nothing(fresh_cache: Path, monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    f, args, ress = _function("note_probe_b")
    assert codegen.bind_compiled(f, args, ress, True) is not None  # a few kB: well under a second
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(codegen, "NOTE_COMPILE_S", 0.0)
    said: list[str] = []
    old = notes.set_sink(said.append)
    try:
        f, args, ress = _function("note_probe_c")
        assert codegen.bind_compiled(f, args, ress, True) is not None
    finally:
        notes.set_sink(old)
    assert capsys.readouterr().err == "" and len(said) == 1 and "note_probe_c" in said[0]


def test_the_estimate_says_the_load_when_the_machine_is_busy(fresh_cache: Path, monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """Compilers share the CPUs: on a machine loaded 3x its CPUs the stated time is 3x the idle estimate."""
    monkeypatch.setattr(codegen, "NOTE_COMPILE_S", 0.0)
    monkeypatch.setattr(codegen, "compile_estimate", lambda n, flags=None: 2.0)
    monkeypatch.setattr(codegen, "_load", lambda: (6.0, 2))
    f, args, ress = _function("note_probe_busy")
    assert codegen.bind_compiled(f, args, ress, True) is not None
    err = capsys.readouterr().err
    assert "about 6 s at this load (6.0 on 2 CPUs)" in err, err
    notes.forget()
    monkeypatch.setattr(codegen, "_load", lambda: (0.5, 2))
    f, args, ress = _function("note_probe_idle")
    assert codegen.bind_compiled(f, args, ress, True) is not None
    err = capsys.readouterr().err
    assert "about 2 s; once" in err and "load" not in err, err
