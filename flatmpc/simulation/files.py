"""Writing result files safely: targets checked before any work, every file written atomically.

Call contract
-------------
``check_output_dir(path, what)``
    Before a run: ``path`` is a folder that exists and is writable, or does not exist and can be
    created (its nearest existing parent is a writable folder). Permission bits are not enough
    (a read-only mount, a pseudo-filesystem such as /proc): a probe, a temporary file in an
    existing folder or a temporary folder in the nearest existing parent of a new one, is
    created and removed at once, so nothing is left. Raises :class:`~flatmpc.errors.FileError`
    (what is wrong, what to do) otherwise.
``check_output_file(path, what)``
    Before a run: ``path`` is not a folder and its folder passes :func:`check_output_dir`.
``atomic_write(path, write)``
    Calls ``write(fh)`` with a binary file handle on a temporary file in ``path``'s folder, then
    flushes, fsyncs and ``os.replace``-s it onto ``path``. On any failure (a full disk, an
    exception in ``write``, KeyboardInterrupt) the temporary file is removed and ``path`` keeps its
    old content or stays absent; an ``OSError`` becomes :class:`~flatmpc.errors.FileError`.
``atomic_write_text(path, text)``
    The same for a text (UTF-8).
``finite_json(obj)``
    ``obj`` with every non-finite float (also numpy scalars and arrays) replaced by None,
    recursively through mappings, lists and tuples, for ``json.dumps(..., allow_nan=False)``.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO

import numpy as np

from flatmpc.errors import FileError

__all__ = ["atomic_write", "atomic_write_text", "check_output_dir", "check_output_file", "finite_json"]


def check_output_dir(path: str | Path, what: str = "output folder") -> Path:
    """``path`` as a Path after checking it can hold new files (module docstring)."""
    p = Path(path).expanduser()
    if p.exists():
        if not p.is_dir():
            raise FileError(
                f"the {what} {str(p)!r} exists and is not a folder; expected a folder (existing or new). "
                "Give another path or remove that file."
            )
        if not os.access(p, os.W_OK | os.X_OK):
            raise FileError(
                f"the {what} {str(p)!r} is not writable; expected a folder you can write to. Give another path "
                "or change its permissions."
            )
        _probe(p, p, what, folder=False)
        return p
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise FileError(
            f"the {what} {str(p)!r} cannot be created: {str(parent)!r} is a file, not a folder. Give another path."
        )
    if not os.access(parent, os.W_OK | os.X_OK):
        raise FileError(
            f"the {what} {str(p)!r} cannot be created: {str(parent)!r} is not writable. Give another path or "
            "change its permissions."
        )
    _probe(parent, p, what, folder=True)
    return p


def _probe(where: Path, target: Path, what: str, folder: bool) -> None:
    """Create and remove a temporary file (or folder) in ``where``; FileError if the system refuses."""
    try:
        if folder:
            os.rmdir(tempfile.mkdtemp(prefix=".flatmpc_probe_", dir=where))
        else:
            fd, tmp = tempfile.mkstemp(prefix=".flatmpc_probe_", suffix=".tmp", dir=where)
            os.close(fd)
            os.unlink(tmp)
    except OSError as exc:
        made = "a folder cannot be created" if folder else "a file cannot be created"
        raise FileError(
            f"the {what} {str(target)!r} cannot hold results: {made} in {str(where)!r} "
            f"({exc.strerror or exc}); expected a folder on a writable filesystem. Give another path."
        ) from None


def check_output_file(path: str | Path, what: str = "output file") -> Path:
    """``path`` as a Path after checking a file can be written there (module docstring)."""
    p = Path(path).expanduser()
    if p.is_dir():
        raise FileError(
            f"the {what} {str(p)!r} is a folder; expected a file path. Give another path or remove that folder."
        )
    if p.exists() and not os.access(p, os.W_OK) and not os.access(p.parent, os.W_OK):
        raise FileError(f"the {what} {str(p)!r} is not writable. Give another path or change its permissions.")
    check_output_dir(p.parent, f"folder of the {what}")
    return p


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], object]) -> Path:
    """Write ``path`` through a temporary file and a rename (module docstring)."""
    p = Path(path)
    if p.is_dir():
        raise FileError(f"cannot write {str(p)!r}: it is a folder. Give a file path or remove that folder.")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    except OSError as exc:
        raise FileError(f"cannot write into {str(p.parent)!r}: {exc.strerror or exc}. {_todo(exc)}") from exc
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, p)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and not isinstance(exc, FileError):
            raise FileError(
                f"writing {str(p)!r} failed: {exc.strerror or exc}; nothing was written (an old file is kept). "
                f"{_todo(exc)}"
            ) from exc
        raise
    return p


def atomic_write_text(path: str | Path, text: str) -> Path:
    """:func:`atomic_write` of a UTF-8 text."""
    data = text.encode("utf-8")
    return atomic_write(path, lambda fh: fh.write(data))


_UMASK: list[int] = []


def _umask() -> int:
    """The process umask, read once (reading it means setting it, so not per file)."""
    if not _UMASK:
        mask = os.umask(0o022)
        os.umask(mask)
        _UMASK.append(mask)
    return _UMASK[0]


def _todo(exc: OSError) -> str:
    import errno

    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "Free disk space or write to another folder."
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "Write to a folder you have write access to."
    return "Check the path and try again."


def finite_json(obj: object) -> object:
    """``obj`` with non-finite floats replaced by None (module docstring)."""
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_json(obj.tolist())
    return obj
