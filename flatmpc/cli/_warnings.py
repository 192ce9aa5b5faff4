"""The command line's warning lines from the runs' warning events, one per message.

Call contract
-------------
``warning_lines(pairs) -> list[str]``: ``pairs`` of (run name, event message); a message that starts with its
run's name is said once for every run that reported it ("warning: a, b: each ..."), any other once.
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = ["warning_lines"]


def warning_lines(pairs: Iterable[tuple[str, str]]) -> list[str]:
    """The lines to print (module docstring), in the order first reported."""
    said: dict[str, list[str]] = {}
    for name, message in pairs:
        own = message.startswith(f"{name} ")
        said.setdefault(message[len(name) + 1:] if own else message, []).append(name if own else "")
    lines = []
    for msg, names in said.items():
        who = [n for n in dict.fromkeys(names) if n]
        lines.append(f"warning: {msg}" if not who else f"warning: {who[0]} {msg}" if len(who) == 1
                     else f"warning: {', '.join(who)}: each {msg}")
    return lines
