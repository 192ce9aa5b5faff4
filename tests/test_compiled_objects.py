"""Separately cached objects (flatmpc.compiled.objects): texts many libraries share are compiled once,
keyed by their text, the flags and the compiler, and linked; parallel compiles; failures keep the
compiler's message; concurrent processes share the cache safely."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled import cache, codegen
from flatmpc.compiled.objects import object_flags, object_headers, one_translation_unit, separate_object, split_objects

needs_cc = pytest.mark.skipif(codegen.find_compiler()[0] is None, reason="no C compiler")

_HEADER = "#ifndef TWICE_H\n#define TWICE_H\ndouble twice(double x);\ndouble third(double x);\n#endif\n"
_TWICE = '#include "twice.h"\ndouble twice(double x) { return 2.0 * x; }\n'
_THIRD = '#include "twice.h"\n#include <math.h>\ndouble third(double x) { return x / 3.0 + 0.0 * sqrt(x * x); }\n'


def _source(rest_body: str, pad: int = 0) -> str:
    """A library: the shared header, two marked sources (object ``t``), its own function."""
    own = f'#include "twice.h"\n{rest_body}\n' + ("/*" + "x" * pad + "*/\n" if pad else "")
    return one_translation_unit(object_headers(_HEADER), separate_object("t", _TWICE), separate_object("t", _THIRD),
                                own)


@pytest.fixture()
def fresh_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(codegen, "_LOADED", {})
    return tmp_path / "cache" / "compiled"


def _call(lib: object, name: str, x: float) -> float:
    import ctypes

    fn = getattr(lib, name)
    fn.restype, fn.argtypes = ctypes.c_double, [ctypes.c_double]
    return float(fn(x))


def test_split_keeps_headers_and_joins_an_objects_texts_in_order() -> None:
    src = _source("double own(double x) { return twice(x) + 1.0; }")
    rest, objects = split_objects(src)
    assert list(objects) == ["t"]
    unit = objects["t"]
    assert unit.index("double twice(double x);") < unit.index("return 2.0 * x") < unit.index("return x / 3.0")
    assert "return 2.0 * x" not in rest and "return x / 3.0" not in rest
    assert "double twice(double x);" in rest and "return twice(x) + 1.0" in rest
    assert "#include \"twice.h\"" not in unit and "#include <math.h>" in unit
    plain = "int f(void) { return 1; }\n"
    assert split_objects(plain) == (plain, {})
    with pytest.raises(ValueError, match="name"):
        separate_object("bad name", _TWICE)
    with pytest.raises(ValueError, match="mark"):
        separate_object("t", separate_object("u", _TWICE))


@needs_cc
def test_marked_source_is_the_same_program_unsplit(tmp_path: Path) -> None:
    """The marks are comments: the joined text compiles as one translation unit as well."""
    cc = codegen.find_compiler()[0]
    c = tmp_path / "whole.c"
    c.write_text(_source("double own(double x) { return twice(x) + third(x); }"))
    out = subprocess.run([*cc, "-fPIC", "-shared", "-o", str(tmp_path / "whole.so"), str(c), "-lm"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    import ctypes

    assert _call(ctypes.CDLL(str(tmp_path / "whole.so")), "own", 3.0) == 7.0


@needs_cc
def test_shared_object_is_compiled_once_and_linked_into_each_library(fresh_cache: Path) -> None:
    before = dict(codegen.stats)
    a, why = codegen.load_library(_source("double own_a(double x) { return twice(x) + 1.0; }"), "library a")
    assert a is not None, why
    assert _call(a, "own_a", 2.0) == 5.0 and _call(a, "third", 3.0) == 1.0
    b, why = codegen.load_library(_source("double own_b(double x) { return twice(x) * third(x); }"), "library b")
    assert b is not None, why
    assert _call(b, "own_b", 3.0) == 6.0
    assert codegen.stats["compiled"] - before["compiled"] == 2
    assert codegen.stats["objects"] - before["objects"] == 1
    objs = sorted(fresh_cache.glob("obj_*.o"))
    assert len(objs) == 1 and objs[0].with_suffix(".c").is_file() and objs[0].with_suffix(".json").is_file()
    assert cache.CacheEntry(fresh_cache, objs[0].stem[4:], prefix="obj_", suffix=".o").verify() is None
    assert not list(fresh_cache.glob("build_*"))
    whole = next(p for p in fresh_cache.glob("fn_*.c") if "own_a" in p.read_text())
    assert "return 2.0 * x" in whole.read_text()  # the whole source is kept next to the library


@needs_cc
def test_object_key_follows_the_flags_and_the_compiler(fresh_cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    small = _source("double own(double x) { return twice(x); }")
    large = _source("double own(double x) { return twice(x); }", pad=codegen.LARGE_SOURCE_BYTES)
    assert codegen.cflags_for(len(small)) != codegen.cflags_for(len(large))
    for src in (small, large):
        lib, why = codegen.load_library(src, "flags")
        assert lib is not None and _call(lib, "own", 1.5) == 3.0, why
    # the shared object takes the level of its own size (-O2), also inside the large library built at -O1:
    # one object for both
    assert len(list(fresh_cache.glob("obj_*.o"))) == 1
    unit = next(iter(split_objects(large)[1].values()))
    assert object_flags(("-O1", "-fPIC"), unit) == ("-O2", "-fPIC") == object_flags(("-O2", "-fPIC"), unit)
    assert object_flags(("-O2", "-fPIC"), unit + " " * codegen.LARGE_SOURCE_BYTES) == ("-O1", "-fPIC")
    cc = codegen.find_compiler()[0]
    monkeypatch.setenv("CC", " ".join([*cc, "-Wall"]))  # another compiler command: another identity
    lib, why = codegen.load_library(small, "another compiler")
    assert lib is not None and _call(lib, "own", 1.5) == 3.0, why
    assert len(list(fresh_cache.glob("obj_*.o"))) == 2


@needs_cc
def test_a_failed_object_compile_gives_the_compilers_message(fresh_cache: Path) -> None:
    bad = one_translation_unit(object_headers(_HEADER), separate_object("t", "double twice(double x) { return x +; }"),
                               "double own(double x) { return twice(x); }\n")
    lib, why = codegen.load_library(bad, "the broken library")
    assert lib is None
    assert why.startswith("the broken library: ") and "failed (exit 1)" in why and "error" in why
    assert not list(fresh_cache.glob("obj_*")) and not list(fresh_cache.glob("fn_*.so"))
    assert not list(fresh_cache.glob("build_*"))


@needs_cc
def test_a_damaged_cached_object_is_rebuilt(fresh_cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    lib, why = codegen.load_library(_source("double own(double x) { return twice(x); }"), "first")
    assert lib is not None, why
    (obj,) = fresh_cache.glob("obj_*.o")
    obj.write_bytes(obj.read_bytes()[: obj.stat().st_size // 2])
    before = codegen.stats["objects"]
    lib, why = codegen.load_library(_source("double own2(double x) { return third(x); }"), "second")
    assert lib is not None and _call(lib, "own2", 3.0) == 1.0, why
    assert codegen.stats["objects"] == before + 1
    man = json.loads(obj.with_suffix(".json").read_text())
    assert man["sha256"] == hashlib.sha256(obj.read_bytes()).hexdigest()


def test_run_compilers_runs_in_parallel_and_keeps_the_order(tmp_path: Path) -> None:
    cmds = [["/bin/sh", "-c", f"sleep 0.6; echo out{k}; exit {k}"] for k in range(4)]
    t0 = time.perf_counter()
    res = cache.run_compilers(cmds, tmp_path, timeout=30, jobs=4)
    wall = time.perf_counter() - t0
    assert [code for code, _ in res] == [0, 1, 2, 3]
    assert [out.strip() for _, out in res] == ["out0", "out1", "out2", "out3"]
    assert wall < 4 * 0.6  # at least two ran at once
    gone = tmp_path / "gone"
    gone.mkdir()
    t0 = time.perf_counter()
    with pytest.raises(cache.CompilerTimeoutError, match=r"longer than 0\.5 s"):
        cache.run_compilers([["/bin/sh", "-c", "sleep 30"]] * 2, gone, timeout=0.5, jobs=2)
    assert time.perf_counter() - t0 < 15 and not gone.exists()  # both stopped; the supervisors removed the folder


_WORKER = textwrap.dedent("""
    import sys, ctypes
    from flatmpc.cgen.daqp_c import CompiledDaqp
    import numpy as np
    q = CompiledDaqp(2, 2, 0)
    q.H[:] = np.eye(2); q.f[:] = [1.0, -1.0]; q.A[:] = np.eye(2)
    q.bupper[:] = [0.5, 0.5]; q.blower[:] = [-0.5, -0.5]
    assert q.setup() >= 0
    flag, _ = q.solve()
    print(flag, *q.x)
""")


@needs_cc
@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_two_processes_building_daqp_at_once_share_the_cache(tmp_path: Path) -> None:
    """Two fresh processes build the vendored DAQP (two objects and a library) into one empty cache at
    the same time: both solve, and every entry left verifies against its manifest."""
    import os

    env = {**os.environ, "FLATMPC_CACHE_DIR": str(tmp_path / "cache")}
    procs = [subprocess.Popen([sys.executable, "-c", _WORKER], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err
        flag, *x = out.split()
        assert int(flag) == 1 and np.allclose([float(v) for v in x], [-0.5, 0.5])
    root = tmp_path / "cache" / "compiled"
    objs = list(root.glob("obj_*.o"))
    assert len(objs) == 2 and len(list(root.glob("fn_*.so"))) == 1
    for o in objs:
        assert cache.CacheEntry(root, o.stem[4:], prefix="obj_", suffix=".o").verify() is None
    assert not list(root.glob("build_*"))


@needs_cc
def test_objects_are_byte_identical_across_builds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Built in a build folder with relative names: another process's build of an object gives the same
    bytes, so two builders racing on one entry agree with each other's manifest."""
    src = _source("double own(double x) { return twice(x); }")
    digests = []
    for name in ("a", "b"):
        monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / name))
        monkeypatch.setattr(codegen, "_LOADED", {})
        lib, why = codegen.load_library(src, name)
        assert lib is not None, why
        (obj,) = (tmp_path / name / "compiled").glob("obj_*.o")
        digests.append(hashlib.sha256(obj.read_bytes()).hexdigest())
    assert digests[0] == digests[1]


@needs_cc
def test_daqp_libraries_share_their_objects(fresh_cache: Path) -> None:
    from flatmpc.cgen.daqp_c import CompiledDaqp, daqp_texts
    from flatmpc.cgen.rows_qp import CompiledSoftQP

    rest, objects = split_objects(one_translation_unit(*daqp_texts()))
    assert sorted(objects) == ["daqp_1", "daqp_2"]
    assert len(rest) < 0.2 * sum(len(u) for u in objects.values())  # the headers only
    CompiledDaqp(2, 2, 0)
    daqp = set(fresh_cache.glob("obj_*.o"))
    assert len(daqp) == 2
    n = np.ones(2)
    CompiledSoftQP(2, 1, np.array([True]), -10 * n, 10 * n, np.ones(1), np.ones(1), np.eye(2), n, np.ones((1, 2)),
                   -np.ones(1), np.ones(1), 1e-9, 100)
    objs = set(fresh_cache.glob("obj_*.o"))  # DAQP's two, shared, and the soft-row QP's own (flatmpc_qp)
    assert daqp < objs and len(objs) == 3 and len(list(fresh_cache.glob("fn_*.so"))) == 2


def test_an_object_takes_the_header_groups_it_names() -> None:
    """Its unit holds the headers of its groups in the source's order (all of them when it names none), so
    that a solver's object does not change with the headers of the library it is part of."""
    src = one_translation_unit(
        "int rest;", object_headers("#define A 1", "a"), object_headers("#define SIZE 4", "sizes"),
        object_headers("#define ALL 1"), separate_object("solver", "int solver;", ("a",)),
        separate_object("kernel", "int kernel;", ("a", "sizes")),
        separate_object("kernel", "int kernel2;", ("a", "sizes")),
        separate_object("everything", "int e;"), separate_object("alone", "int alone;", ()))
    rest, objects = split_objects(src)
    assert objects["solver"] == "#define A 1\nint solver;\n"
    assert objects["kernel"] == "#define A 1\n#define SIZE 4\nint kernel;\nint kernel2;\n"
    assert objects["everything"] == "#define A 1\n#define SIZE 4\n#define ALL 1\nint e;\n"
    assert objects["alone"] == "\nint alone;\n"
    assert "#define SIZE 4" in rest and "int kernel;" not in rest and "int rest;" in rest
    with pytest.raises(ValueError, match="different header groups"):
        split_objects(separate_object("k", "int x;", ("a",)) + separate_object("k", "int y;"))
    with pytest.raises(ValueError, match="letters, digits"):
        object_headers("#define B 1", "no spaces")


_COUNT_FORK_HANDLERS = textwrap.dedent("""
    import ctypes, os, tempfile
    from pathlib import Path
    from flatmpc.compiled import cache
    n = [0]
    prepare = ctypes.CFUNCTYPE(None)(lambda: n.__setitem__(0, n[0] + 1))
    assert ctypes.CDLL(None).__register_atfork(prepare, None, None, None) == 0  # pthread_atfork's glibc entry
    pid = os.fork()  # a fork runs the handler
    if pid == 0:
        os._exit(0)
    os.waitpid(pid, 0)
    forked = n[0]
    res = cache.run_compilers([["/bin/true"]] * 3, Path(tempfile.mkdtemp()), timeout=30, jobs=3)
    print(forked, n[0] - forked, [code for code, _ in res])
""")


@pytest.mark.skipif(not sys.platform.startswith("linux") or not hasattr(__import__("ctypes").CDLL(None),
                    "__register_atfork"), reason="glibc's pthread_atfork")
def test_compilers_start_without_running_fork_handlers() -> None:
    """A background build starts compilers from a pool thread while the constructor's thread runs numpy: a
    fork() there runs OpenBLAS's fork handler, which can wait for OpenBLAS's own busy threads forever (a cold
    MPC-DF build inside concurrent_builds deadlocked so). The supervisor is started without a preexec_fn,
    so CPython uses vfork, which runs no pthread_atfork handler: counted here with a handler of our own."""
    out = subprocess.run([sys.executable, "-c", _COUNT_FORK_HANDLERS], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "1 0 [0, 0, 0]"
