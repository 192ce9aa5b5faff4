"""Parts of a C library that many libraries share, compiled once into cached objects and linked in.

Call contract
-------------
A caller that joins texts into one translation unit (:func:`flatmpc.compiled.codegen.one_translation_unit`,
then :func:`~flatmpc.compiled.codegen.load_library`) marks the texts that are the same in many of
its libraries (a vendored solver's sources)::

    object_headers(text, group="") -> text
        a header those sources need (it stays in the library's own translation unit as well), in the
        header group ``group``
    separate_object(name, text, headers=None) -> text
        a source compiled into the object ``name`` instead of into the library's translation unit
        (texts of one name join in order); ``headers``: the header groups its unit takes (None: all)

``one_translation_unit(*texts)`` joins texts, their ``#include "local.h"`` lines dropped. The
marks are C comments on their own lines: an unmarked build (e.g. a caller's own ``cc`` on the
joined text) compiles the same program. ``split_objects(source) -> (rest, objects)`` takes the
object texts out of a source (the header texts stay) and gives, per object name, its translation
unit: the header texts of the source in the groups it takes (all of them when it names none), in
order, then the object's texts; a source without marks gives ``(source, {})``. An object's cache key is
its unit's text: an object that takes only the header groups it needs (a solver's own headers, not the
sizes of the library it is part of) is shared by every library that holds the same text.

``build_shared(source, compiler, identity, flags, build_dir, root, name, jobs, timeout, announce)``
compiles ``source`` into ``build_dir/name`` (a shared object) with ``flags``
(:func:`~flatmpc.compiled.toolchain.cflags_for` the whole source; an object takes the optimization level
its own size asks for, so that a small shared solver stays at -O2 inside a large library built at -O1;
``announce(sizes)`` is told the bytes of each unit about to be compiled):

* without marks: one compiler call, ``<compiler> <flags> -o name name.c -lm``;
* with marks: each object is looked up in the cache as ``root/obj_<key>.o`` (``key``: sha256 over
  its translation unit, the compiler identity and its flags; the entry verified against its
  manifest, :class:`~flatmpc.compiled.cache.CacheEntry`), the missing ones are compiled together
  with the rest of the source (``-c``, up to ``jobs`` compilers at once, the largest first), then
  linked into the shared
  object; the objects built are committed to the cache after the link. Every compile runs in
  ``build_dir`` with relative file names, so two processes build byte-identical objects.

Returns the number of objects compiled; raises :class:`CompileFailedError` (exit code, output) when a
compiler call fails, and what :func:`~flatmpc.compiled.cache.run_compilers` raises.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path

from flatmpc.compiled.cache import CacheEntry, run_compilers
from flatmpc.compiled.toolchain import cflags_for

__all__ = ["OBJECT_PREFIX", "CompileFailedError", "build_shared", "object_flags", "object_headers",
           "one_translation_unit", "separate_object", "split_objects"]

OBJECT_PREFIX = "obj_"
"""File prefix of a cached object (``obj_<key>.o``, its source ``.c`` and manifest ``.json``)."""

_OPEN = "/*<flatmpc:{kind}{name}>*/"
_CLOSE = "/*</flatmpc:{kind}>*/"
_BLOCK = re.compile(r"\n/\*<flatmpc:(object|headers)(?: ([A-Za-z0-9_.-]+))?(?: ([A-Za-z0-9_.,-]+))?>\*/\n(.*?)"
                    r"\n/\*</flatmpc:\1>\*/\n", re.DOTALL)
_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


class CompileFailedError(Exception):
    """A compiler call exited nonzero (or wrote no output file)."""

    def __init__(self, code: int, output: str) -> None:
        super().__init__(f"exit {code}")
        self.code, self.output = code, output


def _mark(kind: str, name: str, text: str) -> str:
    if "/*<flatmpc:" in text or "/*</flatmpc:" in text:
        raise ValueError("a marked text cannot contain another mark")
    return f"\n{_OPEN.format(kind=kind, name=name)}\n{text}\n{_CLOSE.format(kind=kind)}\n"


def _check_name(what: str, name: str) -> None:
    if not _NAME.match(name):
        raise ValueError(f"{what}: expected a name of letters, digits, '_', '.', '-', received {name!r}")


def object_headers(text: str, group: str = "") -> str:
    """``text`` (a header) marked as needed by the separately compiled objects that take the header group
    ``group`` (module docstring).

    Raises
    ------
    ValueError
        ``group`` (when given) is not made of letters, digits, ``_``, ``.``, ``-``.
    """
    if group:
        _check_name("object_headers", group)
    return _mark("headers", f" {group}" if group else "", text)


def separate_object(name: str, text: str, headers: tuple[str, ...] | None = None) -> str:
    """``text`` (a C source) marked to be compiled into the cached object ``name`` (module docstring), its
    unit taking the header groups ``headers`` (None: every header of the source; ``()``: none).

    Raises
    ------
    ValueError
        ``name`` or a group is not made of letters, digits, ``_``, ``.``, ``-``.
    """
    _check_name("separate_object", name)
    for g in headers or ():
        _check_name("separate_object", g)
    groups = "" if headers is None else " " + (",".join(headers) or ",")
    return _mark("object", f" {name}{groups}", text)


def split_objects(source: str) -> tuple[str, dict[str, str]]:
    """``(rest, {object name: its translation unit})`` of a marked source (module docstring).

    Raises
    ------
    ValueError
        Two texts of one object name take different header groups.
    """
    headers: list[tuple[str, str]] = []  # (group, text)
    parts: dict[str, list[str]] = {}
    needs: dict[str, frozenset[str] | None] = {}
    for m in _BLOCK.finditer(source):
        if m.group(1) == "headers":
            headers.append((m.group(2) or "", m.group(4)))
            continue
        name, groups = m.group(2), m.group(3)
        want = None if groups is None else frozenset(g for g in groups.split(",") if g)
        if name in needs and needs[name] != want:
            raise ValueError(f"split_objects: the texts of object {name!r} take different header groups "
                             f"({sorted(needs[name] or ['all'])} and {sorted(want or ['all'])}); mark them alike")
        needs[name] = want
        parts.setdefault(name, []).append(m.group(4))
    if not parts:
        return source, {}
    rest = _BLOCK.sub(lambda m: "\n" + m.group(4) + "\n" if m.group(1) == "headers" else "\n", source)

    def head(want: frozenset[str] | None) -> str:
        return "\n".join(t for g, t in headers if want is None or g in want)

    return rest, {name: head(needs[name]) + "\n" + "\n".join(texts) + "\n" for name, texts in parts.items()}


_LOCAL_INCLUDE = re.compile(r'^[ \t]*#include[ \t]+"[^"]+"[ \t]*$', re.MULTILINE)


def one_translation_unit(*texts: str) -> str:
    """C sources and headers joined into one translation unit: their ``#include "local.h"`` lines
    dropped (the caller passes every local file once, headers before their users; ``<system>``
    includes stay)."""
    return "\n".join(_LOCAL_INCLUDE.sub("", t) for t in texts)



def _object_key(unit: str, identity: str, flags: tuple[str, ...]) -> str:
    return hashlib.sha256("\0".join(["object", unit, identity, *flags]).encode()).hexdigest()[:32]


def _cached_copy(entry: CacheEntry, dest: Path) -> bool:
    """A verified cached object linked (or copied) to ``dest``; False when there is none."""
    if entry.verify() is not None:
        return False
    try:
        os.link(entry.so, dest)  # the inode stays ours even if another process replaces the entry now
    except FileNotFoundError:
        return False
    except OSError:
        try:
            shutil.copyfile(entry.so, dest)
        except FileNotFoundError:
            return False
    return True


def build_shared(source: str, compiler: list[str], identity: str, flags: tuple[str, ...], build_dir: Path,
                 root: Path, name: str, jobs: int, timeout: float | None = None,
                 announce: Callable[[list[int]], None] | None = None) -> int:
    """Compile ``source`` into ``build_dir/name`` (module docstring); the number of objects compiled.

    ``build_dir/<stem>.c`` holds the whole source afterwards (``<stem>``: ``name`` without its
    suffix); ``announce``, when given, is called with the sizes [bytes] of the translation units
    about to be compiled, before the first compiler starts.
    """
    rest, objects = split_objects(source)
    stem = name.rsplit(".", 1)[0]
    (build_dir / f"{stem}.c").write_text(source)
    say = announce or (lambda sizes: None)
    if not objects:
        say([len(source.encode())])
        _check(run_compilers([[*compiler, *flags, "-o", name, f"{stem}.c", "-lm"]], build_dir, timeout, 1,
                             build_dir), build_dir, [name])
        return 0
    cflags = tuple(f for f in flags if f != "-shared")
    todo: list[tuple[CacheEntry, str, tuple[str, ...]]] = []  # (entry, local file stem, its flags)
    linked = []
    for unit in objects.values():
        oflags = object_flags(cflags, unit)
        entry = CacheEntry(root, _object_key(unit, identity, oflags), prefix=OBJECT_PREFIX, suffix=".o")
        local = f"{OBJECT_PREFIX}{entry.key}"
        if f"{local}.o" in linked:  # two names with the same text: one object
            continue
        linked.append(f"{local}.o")
        if not _cached_copy(entry, build_dir / f"{local}.o"):
            (build_dir / f"{local}.c").write_text(unit)
            todo.append((entry, local, oflags))
    (build_dir / f"{stem}_rest.c").write_text(rest)
    if not todo:
        say([len(rest.encode())])
        _check(run_compilers([[*compiler, *flags, "-o", name, f"{stem}_rest.c", *linked, "-lm"]], build_dir, timeout,
                             1, build_dir), build_dir, [name])
        return 0
    unit_flags = {local: oflags for _, local, oflags in todo}
    unit_flags[f"{stem}_rest"] = cflags
    stems = list(unit_flags)
    sizes = {k: (build_dir / f"{k}.c").stat().st_size for k in stems}
    stems.sort(key=lambda k: -sizes[k])  # the largest first: they finish together on fewer compilers than jobs
    say([sizes[k] for k in stems])
    results = run_compilers([[*compiler, *unit_flags[k], "-c", "-o", f"{k}.o", f"{k}.c"] for k in stems],
                            build_dir, timeout, jobs, build_dir)
    _check(results, build_dir, [f"{k}.o" for k in stems])
    _check(run_compilers([[*compiler, *flags, "-o", name, f"{stem}_rest.o", *linked, "-lm"]], build_dir, timeout, 1,
                         build_dir), build_dir, [name])
    for entry, local, _ in todo:
        entry.commit(build_dir / f"{local}.o", build_dir / f"{local}.c")
    return len(todo)


def object_flags(cflags: tuple[str, ...], unit: str) -> tuple[str, ...]:
    """``cflags`` with the optimization level :func:`~flatmpc.compiled.toolchain.cflags_for` gives ``unit``'s size."""
    level = next((f for f in cflags_for(len(unit.encode())) if f.startswith("-O")), None)
    if level is None:
        return cflags
    return tuple(level if f.startswith("-O") else f for f in cflags)


def _check(results: list[tuple[int, str]], build_dir: Path, outputs: list[str]) -> None:
    for (code, output), out in zip(results, outputs, strict=True):
        if code != 0 or not (build_dir / out).is_file():
            raise CompileFailedError(code, output)
