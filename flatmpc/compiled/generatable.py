"""Whether CasADi's generated C of a Function can be compiled: a rootfinder inside cannot.

Call contract
-------------
CasADi generates a Function that calls one it cannot write as C (a ``newton`` rootfinder, an
NLP solver, CVODES) with an ``#error`` line in its place, and says so in a ``CasADi - ...
WARNING`` line on ``sys.stderr``. ``with codegen_warnings() as lines:`` takes those lines aside
while a CodeGenerator adds and dumps; ``not_generatable(source, lines)`` then says what cannot be
generated (``"rf (a Newton rootfinder)"``), or None for a source that compiles. The callers refuse
such a source before any compiler runs: the build is not attempted (it failed on every run, about
1.5 s each, after printing CasADi's warning and gcc's ``#error``).
"""

from __future__ import annotations

import contextlib
import io
import re
from collections.abc import Iterator

__all__ = ["codegen_warnings", "not_generatable"]

_FUNCTION = re.compile(r'The function "([^"]+)", which is of type "([^"]+)" cannot be code generated')


@contextlib.contextmanager
def codegen_warnings() -> Iterator[list[str]]:
    """CasADi's lines on ``sys.stderr`` during the block, in a list (the block's other stderr output is kept
    with them: a CodeGenerator writes nothing else)."""
    lines: list[str] = []
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf):
            yield lines
    finally:
        lines.extend(ln for ln in buf.getvalue().splitlines() if ln.strip())


def not_generatable(source: str, lines: list[str]) -> str | None:
    """What in a generated ``source`` cannot be compiled (the functions CasADi named in ``lines``), or None."""
    if "#error" not in source:
        return None
    found = dict(_FUNCTION.findall("\n".join(lines)))
    if not found:
        m = re.search(r"#error\s+(.*)", source)
        return f"a part CasADi cannot generate ({m.group(1).strip() if m else 'an #error in its C'})"
    return ", ".join(f"{name} (a {kind} {'rootfinder' if kind.lower() in ('newton', 'kinsol') else 'solver'})"
                     for name, kind in found.items())
