"""One-line notes to the user about how a run is carried out (not errors): ``note: <text>`` on stderr.

A note says something the user would otherwise only find in metadata: a long setup and its
estimated time, a fallback to a slower evaluation mode and why. Each distinct text is said at
most once per process, so a note raised in a loop (every controller of a sweep, every step)
is one line.

Call contract
-------------
``note(text, key=None)`` writes ``note: <text>`` to the current sink (default: ``sys.stderr``,
looked up at each call, so pytest's capture and a redirected stderr see it) unless that text
(or, when given, that ``key``: one note for texts that differ only in detail) was already
noted. ``set_sink(callable | None)`` replaces the sink (None: back to stderr) and returns the
previous one; ``notes_said()`` returns the texts noted so far; ``forget()`` clears that memory
(tests).
"""

from __future__ import annotations

import sys
from collections.abc import Callable

__all__ = ["forget", "note", "notes_said", "set_sink"]

_SAID: list[str] = []
_SINK: list[Callable[[str], None] | None] = [None]


def _stderr(line: str) -> None:
    try:
        sys.stdout.flush()
    except (OSError, ValueError):
        pass
    try:
        print(line, file=sys.stderr, flush=True)
    except (OSError, ValueError):  # a closed stderr: a note is not worth failing the run
        pass


def note(text: str, key: str | None = None) -> None:
    """Say ``note: <text>`` once per process, per text or per ``key`` (module docstring)."""
    text = " ".join(str(text).split())
    ident = text if key is None else f"key:{key}"
    if ident in _SAID:
        return
    _SAID.append(ident)
    (_SINK[0] or _stderr)(f"note: {text}")


def set_sink(sink: Callable[[str], None] | None) -> Callable[[str], None] | None:
    """Send notes to ``sink`` (None: stderr); returns the previous sink."""
    old = _SINK[0]
    _SINK[0] = sink
    return old


def notes_said() -> tuple[str, ...]:
    """The texts (or ``key:<key>``) noted so far in this process."""
    return tuple(_SAID)


def forget() -> None:
    """Forget the texts noted so far (each may be said again)."""
    _SAID.clear()
