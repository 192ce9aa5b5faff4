"""CasADi's own warnings during a run, kept off the console (and in the result's metadata).

CasADi's Functions report evaluation trouble themselves, one ``CasADi - <date> WARNING(...)``
line at a time through Python's ``sys.stderr`` ("NaN detected for output ...", "Inf detected"
from a Newton rootfinder inside the flatness maps evaluated far outside its box: a dump of such
lines per call), ahead of and beside the one message flatmpc gives for the same event. The
simulator turns every such event into its own outcome (a logged fallback, a DivergenceError),
so during the closed loop those lines are taken aside.

Call contract
-------------
``with casadi_output() as lines:`` replaces ``sys.stderr`` for the block by a filter that
passes every line through to the original stream except CasADi's (lines starting with
``"CasADi - "``), which it appends to ``lines`` (the first :data:`MAX_LINES`; the rest are
counted in a last line), and restores ``sys.stderr`` at the end, however the block ends.
Nothing is filtered (and ``lines`` stays empty) when ``FLATMPC_DEBUG`` is set: the messages
are wanted then.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from collections.abc import Iterator
from typing import TextIO

__all__ = ["MAX_LINES", "casadi_output"]

MAX_LINES = 50
"""At most this many CasADi lines are kept (the first ones)."""
_PREFIX = "CasADi - "


class _Filter(io.TextIOBase):
    """A text stream that diverts CasADi's lines and passes the rest to ``target``."""

    def __init__(self, target: TextIO, lines: list[str]) -> None:
        super().__init__()
        self._target, self._lines, self._buf, self.dropped = target, lines, "", 0

    def write(self, s: str) -> int:
        self._buf += s
        while "\n" in self._buf:
            line, self._buf = self._buf.split("\n", 1)
            self._route(line + "\n")
        if self._buf and not _PREFIX.startswith(self._buf[: len(_PREFIX)]):  # not the start of a CasADi line
            self._target.write(self._buf)
            self._buf = ""
        return len(s)

    def _route(self, text: str) -> None:
        if text.startswith(_PREFIX):
            if len(self._lines) < MAX_LINES:
                self._lines.append(text.rstrip("\n"))
            else:
                self.dropped += 1
        else:
            self._target.write(text)

    def flush(self) -> None:
        if self._buf:
            self._route(self._buf)
            self._buf = ""
        self._target.flush()

    def fileno(self) -> int:
        return self._target.fileno()

    def isatty(self) -> bool:
        return self._target.isatty()

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return getattr(self._target, "encoding", "utf-8")


@contextlib.contextmanager
def casadi_output() -> Iterator[list[str]]:
    """CasADi's stderr lines taken aside for the block (module docstring)."""
    lines: list[str] = []
    if os.environ.get("FLATMPC_DEBUG", "").strip() not in ("", "0"):
        yield lines
        return
    old = sys.stderr
    filt = _Filter(old, lines)
    sys.stderr = filt
    try:
        yield lines
    finally:
        try:
            filt.flush()
        finally:
            if sys.stderr is filt:
                sys.stderr = old
            if filt.dropped:
                lines.append(f"... and {filt.dropped} more CasADi lines")
