"""Compiling an exported controller without make: the shared library, the test and the bench.

Call contract
-------------
``so = build_shared(out_dir, tag)`` compiles the library's translation units
(:data:`flatmpc.export.cgen.C_SOURCES`; those of a step with QP rows,
:data:`flatmpc.cgen.render_rows.ROWS_C_SOURCES` with ``-Idaqp``, when ``out_dir`` holds
``<tag>_kernel.c``) into ``out_dir/lib<tag>.so`` (double precision), the
same sources and flags as ``make shared``; the objects are kept in ``out_dir/obj-f64`` (``obj-f32``
for single precision) and reused by the later builds of the same export.
``exe = build_program(out_dir, tag, "test" | "bench", single=False)`` compiles ``test_<tag>`` /
``bench_<tag>`` (``_f32`` with ``single=True``).
``run_program(exe, *args)`` runs one and returns (exit code, stdout). DAQP's sources of a rows export are the same in
every export: their objects are kept in the compiled cache (``<cache>/export_objects``, keyed by the
sources, the compiler and the flags) and copied from there into later exports. The compiler is the one
:func:`flatmpc.compiled.codegen.find_compiler` finds (``$CC``, else cc/gcc/clang on PATH);
:func:`compiler_or_reason` says why there is none (the tests skip with that message).
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
from pathlib import Path

from flatmpc.cgen.render import C_SOURCES
from flatmpc.cgen.render_rows import ROWS_C_SOURCES
from flatmpc.compiled.codegen import find_compiler
from flatmpc.errors import ConfigurationError

__all__ = ["CFLAGS", "build_program", "build_shared", "compiler_or_reason", "run_program"]

CFLAGS: tuple[str, ...] = ("-O2", "-std=c99", "-Wall", "-Wextra", "-Wno-unused-parameter")
"""The Makefile's default CFLAGS (kept equal to Makefile.in)."""


def compiler_or_reason() -> tuple[list[str] | None, str]:
    """``(compiler command, "")`` or ``(None, why there is none)``."""
    cc, ident = find_compiler()
    return (cc, "") if cc is not None else (None, ident)


def _compiler() -> list[str]:
    cc, why = compiler_or_reason()
    if cc is None:
        raise ConfigurationError(f"building the exported C needs a C compiler: {why}. Install gcc or set CC.")
    return cc


def _run_cc(cmd: list[str], cwd: Path) -> None:
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=900)
    if out.returncode != 0:
        raise ConfigurationError(
            f"compiling the exported C failed: {shlex.join(cmd)} (exit {out.returncode}):\n"
            f"{(out.stderr or out.stdout).strip()[-2000:]}"
        )


def _is_rows(d: Path, tag: str) -> bool:
    """Whether the export in ``d`` is the step with QP rows (it has ``<tag>_kernel.c``)."""
    return (d / f"{tag}_kernel.c").is_file()


def _objects(d: Path, tag: str, single: bool) -> list[str]:
    """The library's object files (position independent), compiled once per precision.

    An object is rebuilt when it is older than its source or any other source or header of the export
    (the kernel's translation unit includes them).
    """
    rows = _is_rows(d, tag)
    if rows and single:
        raise ConfigurationError(f"the exported step with QP rows {tag} is double precision only; build it without "
                                 "single=True (make, not make single).")
    sub = d / ("obj-f32" if single else "obj-f64")
    sub.mkdir(exist_ok=True)
    deps = [*d.glob("*.h"), *(d.glob("daqp/*.h") if rows else ()), *(d.glob("flatmpc_*.c") if rows else ())]
    if rows:
        deps.append(d / f"{tag}_casadi.c")
    newest_h = max((h.stat().st_mtime for h in deps), default=0.0)
    objs, cmds, shared = [], [], []
    for s in (x.format(tag=tag) for x in (ROWS_C_SOURCES if rows else C_SOURCES)):
        src, obj = d / s, sub / (Path(s).stem + ".o")
        if not obj.is_file() or obj.stat().st_mtime < max(src.stat().st_mtime, newest_h):
            defs = ["-DFLATMPC_SINGLE"] if single else []
            inc = ["-Idaqp"] if rows else []
            cmd = [*_compiler(), *CFLAGS, *defs, *inc, "-fPIC", "-c", s, "-o", str(obj.relative_to(d))]
            cached = _cached_object(d, s, cmd) if s.startswith("daqp/") else None
            if cached is not None and cached.is_file():
                shutil.copyfile(cached, obj)
            else:
                cmds.append(cmd)
                if cached is not None:
                    shared.append((obj, cached))
        objs.append(str(obj.relative_to(d)))
    if cmds:
        from flatmpc.notes import note

        size = sum((d / c[c.index("-c") + 1]).stat().st_size for c in cmds)
        note(f"compiling the exported {tag} ({len(cmds)} C file(s), {size / 1e3:.0f} kB; about "
             f"{max(1, round(size / 1e5))} s, once: the objects are kept in {sub.name})", key=f"export-build:{d}:{sub}")
    _run_all(cmds, d)
    for obj, cached in shared:  # into the cache for the next export (written whole, then renamed)
        cached.parent.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_suffix(f".{os.getpid()}.tmp")
        shutil.copyfile(obj, tmp)
        os.replace(tmp, cached)
    return objs


def _cached_object(d: Path, source: str, cmd: list[str]) -> Path | None:
    """The compiled cache's path of a vendored source's object: keyed by its text, every header of its folder,
    the compiler identity and the command (None when the cache folder cannot be named)."""
    from flatmpc.compiled.codegen import cache_dir, find_compiler

    h = hashlib.sha256()
    for part in (find_compiler()[1], shlex.join(cmd), (d / source).read_text()):
        h.update(part.encode())
    for hdr in sorted((d / source).parent.glob("*.h")):
        h.update(hdr.read_bytes())
    try:
        return cache_dir() / "export_objects" / f"{h.hexdigest()[:40]}.o"
    except (OSError, RuntimeError):
        return None


def _run_all(cmds: list[list[str]], cwd: Path) -> None:
    """Run the compiler commands, as many at once as there are CPUs; a failure raises (as :func:`_run_cc`)."""
    from concurrent.futures import ThreadPoolExecutor

    from flatmpc.compiled.toolchain import compile_jobs

    if not cmds:
        return
    with ThreadPoolExecutor(max_workers=max(1, min(len(cmds), compile_jobs()))) as pool:
        list(pool.map(lambda c: _run_cc(c, cwd), cmds))


def build_shared(out_dir: str | Path, tag: str) -> Path:
    """``out_dir/lib<tag>.so`` from the exported sources (double precision); returns its path."""
    d = Path(out_dir)
    so = d / f"lib{tag}.so"
    _run_cc([*_compiler(), "-shared", "-o", so.name, *_objects(d, tag, False), "-lm"], d)
    return so


def build_program(out_dir: str | Path, tag: str, which: str, single: bool = False) -> Path:
    """The C ``test`` or ``bench`` program of the export, linked with its sources; returns its path."""
    if which not in ("test", "bench"):
        raise ConfigurationError(f"build_program: expected 'test' or 'bench', received {which!r}.")
    d = Path(out_dir)
    exe = d / (f"{which}_{tag}" + ("_f32" if single else ""))
    defs = ["-DFLATMPC_SINGLE"] if single else []
    _run_cc([*_compiler(), *CFLAGS, *defs, "-o", exe.name, f"{which}_{tag}.c", *_objects(d, tag, single), "-lm"], d)
    return exe


def run_program(exe: str | Path, *args: str, timeout: float = 600.0) -> tuple[int, str]:
    """Run a built program; returns (exit code, stdout + stderr)."""
    out = subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=timeout)
    return out.returncode, (out.stdout + out.stderr)
