"""The on-disk cache of compiled shared objects: verified entries, a supervised compiler run.

Call contract
-------------
``entry = CacheEntry(root, key)`` names ``root/fn_<key>.so``, its C source ``fn_<key>.c`` and its
manifest ``fn_<key>.json``; ``CacheEntry(root, key, prefix="obj_", suffix=".o")`` a separately
compiled object (:mod:`flatmpc.compiled.objects`) the same way. :attr:`CacheEntry.so` is the
built file either way.

``entry.verify() -> str | None``
    None when the shared object exists and matches its manifest (size and sha256 of the whole
    file, written after a complete build); else the reason it does not (missing, no manifest,
    wrong size, wrong hash, manifest not readable). Nothing is loaded: a truncated or garbage
    file is rejected here instead of being mapped by ``dlopen`` (a truncated ``.so`` that is
    mapped dies with SIGBUS when the missing pages are touched). A verified entry is
    remembered per process by ``(inode, size, mtime)``, so each file is hashed once.
``entry.discard()``
    Remove the shared object and its manifest (a failed entry, before it is rebuilt).
``entry.commit(built_so, c_file)``
    Move a freshly built shared object (and its source) into place with ``os.replace`` and
    then write the manifest (temp file + rename): an entry without a manifest is never trusted,
    so a build interrupted between the two steps is rebuilt, not loaded.

``run_compiler(cmd, build_dir, timeout, cwd)`` runs the compiler command and returns
``(returncode, output)``; raises :class:`CompilerTimeoutError` after ``timeout`` seconds.
``run_compilers(cmds, build_dir, timeout, jobs, cwd)`` runs several, at most ``jobs`` at once, and
returns their ``(returncode, output)`` in order (each command has its own timeout, counted from its
start; one that times out stops them all). Every compiler runs in its own session under a
``/bin/sh`` supervisor that, when the Python process dies (its watchdog notices within a second) or
asks it to stop (SIGTERM to its process group on timeout, KeyboardInterrupt or any other
exception), kills the compiler and everything it started and removes ``build_dir``; its output goes
to a file in ``build_dir`` (no pipe to fill). The supervisor is started without a ``preexec_fn``, so
CPython uses ``vfork``: no ``pthread_atfork`` handler runs, which matters when the call comes from a
thread while another one is inside OpenBLAS (whose fork handler then waits for its own threads
forever: a background build, :mod:`flatmpc.compiled.deferred`, deadlocked so next to the
constructor's numpy work). A run whose thread has set an event in :data:`CANCEL` stops its
compilers when the event is set and raises :class:`BuildCancelledError` (a background build,
:mod:`flatmpc.compiled.deferred`). ``cwd`` (default: unchanged) is the compilers' working folder:
a build in ``build_dir`` with relative file names gives the same bytes in every process. The
timeout is ``$FLATMPC_CC_TIMEOUT`` seconds when set, else :data:`DEFAULT_TIMEOUT`.

``new_build_dir(root)`` creates ``root/build_<pid>_<random>``; ``sweep_stale_builds(root)``
removes the ``build_*`` folders of processes that no longer exist (left by a ``kill -9`` of the
whole process group, the one case the supervisor cannot clean up after).
"""

from __future__ import annotations

import contextvars
import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path

from flatmpc.errors import ConfigurationError

__all__ = [
    "CANCEL",
    "DEFAULT_TIMEOUT",
    "BuildCancelledError",
    "CacheEntry",
    "CompilerTimeoutError",
    "compiler_timeout",
    "new_build_dir",
    "run_compiler",
    "run_compilers",
    "sweep_stale_builds",
]

DEFAULT_TIMEOUT = 600.0
"""Seconds a compiler run may take before it is killed (``$FLATMPC_CC_TIMEOUT`` overrides)."""
ENV_TIMEOUT = "FLATMPC_CC_TIMEOUT"
_MANIFEST_FORMAT = "flatmpc.compiled.manifest"
_VERIFIED: dict[str, tuple[int, int, int]] = {}
_VLOCK = threading.Lock()

# The supervisor: runs "$@" in the background and forwards its exit code; on SIGTERM it ignores
# further TERMs, signals its whole process group (the compiler and its children), waits for
# them and removes the build folder ($0). A watchdog subshell sends it that SIGTERM when the
# Python process dies: on Linux when the supervisor's parent changes (it is re-parented, even
# while the dead Python process is a zombie; read from /proc with the shell's own `read`), else
# when the parent's pid is gone; it is stopped when the compiler ends.
_SUPERVISOR = (
    'trap \'trap "" TERM; kill -TERM 0 2>/dev/null; wait; rm -rf "$0"; exit 143\' TERM; '
    '"$@" & c=$!; '
    '( if [ -r /proc/$$/stat ]; then '
    'while read -r _ _ _ pp _ < /proc/$$/stat && [ "$pp" = "$PPID" ]; do sleep 1; done; '
    'else while kill -0 "$PPID" 2>/dev/null; do sleep 1; done; fi; kill -TERM $$ ) >/dev/null 2>&1 & w=$!; '
    'wait $c; r=$?; kill $w 2>/dev/null; exit $r'
)


class CompilerTimeoutError(Exception):
    """The compiler ran longer than its timeout (it was killed)."""


class BuildCancelledError(Exception):
    """The build was stopped through :data:`CANCEL` (its compilers were killed)."""


CANCEL: contextvars.ContextVar[threading.Event | None] = contextvars.ContextVar("flatmpc_cc_cancel", default=None)
"""Set by a background build's thread: when the event is set, :func:`run_compilers` stops."""


def compiler_timeout() -> float:
    """The compiler timeout [s]: ``$FLATMPC_CC_TIMEOUT`` when set, else :data:`DEFAULT_TIMEOUT`."""
    text = os.environ.get(ENV_TIMEOUT, "").strip()
    if not text:
        return DEFAULT_TIMEOUT
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not (value > 0 and value < float("inf")):
        raise ConfigurationError(
            f"{ENV_TIMEOUT} must be a number of seconds > 0, received {text!r}; set it to e.g. 600 or unset it."
        )
    return value


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class CacheEntry:
    """One cached shared object and its manifest (see the module docstring)."""

    def __init__(self, root: Path, key: str, prefix: str = "fn_", suffix: str = ".so") -> None:
        self.root = root
        self.key = key
        self.prefix = prefix
        self.so = root / f"{prefix}{key}{suffix}"
        self.c_file = root / f"{prefix}{key}.c"
        self.manifest = root / f"{prefix}{key}.json"

    def verify(self) -> str | None:
        """None when the shared object matches its manifest, else why not (nothing is loaded)."""
        try:
            st = os.stat(self.so)
        except FileNotFoundError:
            return "not built yet"
        except OSError as exc:
            return f"cannot stat {self.so.name}: {exc}"
        stamp = (st.st_ino, st.st_size, st.st_mtime_ns)
        with _VLOCK:
            if _VERIFIED.get(str(self.so)) == stamp:
                return None
        try:
            man = json.loads(self.manifest.read_text())
        except FileNotFoundError:
            return f"{self.so.name} has no manifest {self.manifest.name} (an interrupted build)"
        except (OSError, ValueError) as exc:
            return f"its manifest {self.manifest.name} is unreadable ({exc})"
        if not isinstance(man, dict) or man.get("format") != _MANIFEST_FORMAT:
            return f"{self.manifest.name} is not a flatmpc manifest"
        if man.get("size") != st.st_size:
            return f"{self.so.name} has {st.st_size} bytes, its manifest says {man.get('size')} (damaged file)"
        try:
            digest = _sha256(self.so)
        except OSError as exc:
            return f"cannot read {self.so.name}: {exc}"
        if digest != man.get("sha256"):
            return f"the sha256 of {self.so.name} does not match its manifest (damaged file)"
        with _VLOCK:
            _VERIFIED[str(self.so)] = stamp
        return None

    def discard(self) -> None:
        """Remove the shared object and its manifest (missing files are fine)."""
        with _VLOCK:
            _VERIFIED.pop(str(self.so), None)
        for p in (self.manifest, self.so):
            try:
                p.unlink()
            except FileNotFoundError:
                pass

    def commit(self, built_so: Path, c_file: Path) -> None:
        """Move a complete build into place, then write its manifest (module docstring)."""
        size, digest = built_so.stat().st_size, _sha256(built_so)
        os.replace(c_file, self.c_file)  # kept next to the .so for inspection
        os.replace(built_so, self.so)
        text = json.dumps({"format": _MANIFEST_FORMAT, "version": 1, "size": size, "sha256": digest})
        fd, tmp = tempfile.mkstemp(prefix=f".{self.prefix}{self.key}.", suffix=".json.tmp", dir=self.root)
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
            os.chmod(tmp, 0o644)
            os.replace(tmp, self.manifest)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def new_build_dir(root: Path) -> Path:
    """A fresh ``root/build_<pid>_<random>`` folder (the pid lets a later sweep find it stale)."""
    return Path(tempfile.mkdtemp(prefix=f"build_{os.getpid()}_", dir=root))


def sweep_stale_builds(root: Path) -> list[Path]:
    """Remove ``build_<pid>_*`` folders under ``root`` whose process is gone; returns them."""
    removed = []
    try:
        candidates = list(root.glob("build_*"))
    except OSError:
        return removed
    for d in candidates:
        parts = d.name.split("_")
        if len(parts) < 3 or not parts[1].isdigit() or not d.is_dir():
            continue
        pid = int(parts[1])
        if pid == os.getpid() or _alive(pid):
            continue
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError as exc:
        return exc.errno != errno.ESRCH
    return True


def run_compiler(cmd: list[str], build_dir: Path, timeout: float | None = None,
                 cwd: Path | None = None) -> tuple[int, str]:
    """Run ``cmd`` supervised (module docstring); ``(returncode, stderr + stdout)``.

    Raises
    ------
    CompilerTimeoutError
        It ran longer than ``timeout`` seconds (default :func:`compiler_timeout`); it was killed
        and ``build_dir`` removed.
    OSError
        The command could not be started.
    """
    return run_compilers([cmd], build_dir, timeout, 1, cwd)[0]


def run_compilers(cmds: list[list[str]], build_dir: Path, timeout: float | None = None, jobs: int = 1,
                  cwd: Path | None = None) -> list[tuple[int, str]]:
    """Run ``cmds`` supervised, at most ``jobs`` at once (module docstring); their ``(returncode, output)``.

    Raises
    ------
    CompilerTimeoutError
        One ran longer than ``timeout`` seconds (default :func:`compiler_timeout`); all were
        killed and ``build_dir`` removed.
    OSError
        A command could not be started (the ones running are stopped).
    """
    limit = compiler_timeout() if timeout is None else float(timeout)
    stop = CANCEL.get()
    todo = list(enumerate(cmds))
    running: dict[int, tuple[subprocess.Popen, float, Path]] = {}
    results: list[tuple[int, str]] = [(0, "")] * len(cmds)
    try:
        while todo or running:
            if stop is not None and stop.is_set():
                raise BuildCancelledError("the build was stopped")
            while todo and len(running) < max(1, int(jobs)):
                k, cmd = todo.pop(0)
                log = build_dir / f".cc_{k}.log"
                with open(log, "w") as fh:
                    proc = subprocess.Popen(
                        ["/bin/sh", "-c", _SUPERVISOR, str(build_dir), *cmd],
                        stdout=fh,
                        stderr=subprocess.STDOUT,
                        stdin=subprocess.DEVNULL,
                        cwd=cwd,
                        start_new_session=True,
                    )  # no preexec_fn: CPython then starts the child with vfork, which runs no fork handler
                running[k] = (proc, time.monotonic(), log)
            finished = [k for k, (proc, _, _) in running.items() if proc.poll() is not None]
            for k in finished:
                proc, _, log = running.pop(k)
                results[k] = (proc.returncode, log.read_text(errors="replace"))
            if finished:
                continue
            now = time.monotonic()
            if any(now - t0 > limit for _, t0, _ in running.values()):
                raise CompilerTimeoutError(
                    f"the C compiler ran longer than {limit:g} s and was stopped; raise {ENV_TIMEOUT} (seconds) or "
                    "use the buffer mode"
                )
            if len(running) == 1:
                proc, t0, _ = next(iter(running.values()))
                try:
                    proc.wait(timeout=max(min(limit - (now - t0), 0.05), 0.001))
                except subprocess.TimeoutExpired:
                    pass
            else:
                time.sleep(0.002)
    except BaseException:  # a timeout, KeyboardInterrupt, SystemExit, ...: never leave a compiler behind
        for proc, _, _ in running.values():
            _stop(proc)
        raise
    return results


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the supervisor's process group (it cleans up), SIGKILL if it lingers."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        proc.wait()
