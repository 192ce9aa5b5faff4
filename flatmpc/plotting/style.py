"""The look of every flatmpc figure, in one place.

Call contract
-------------
``pyplot()`` imports matplotlib with the Agg backend (files, no display) and returns ``pyplot``.
``axis_label(name, unit)`` is ``"name [unit]"`` (``"name [-]"`` for a unitless signal): every axis
says its unit. ``draw_reference(ax, t, y)`` draws a setpoint or planned trajectory (black dashed,
labelled once per axis); ``draw_limits(ax, low, high)`` draws the finite sides of a limit (red
dotted, labelled once per axis), ``draw_range`` a verification range (grey dotted).
``run_color(i)`` is the colour of the i-th run, the same in every figure. ``save(fig, path)``
writes the PNG whole (temporary file + rename) at :data:`DPI` and closes the figure.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

__all__ = ["DPI", "LIMIT", "RANGE", "REFERENCE", "axis_label", "draw_limits", "draw_range", "draw_reference",
           "pyplot", "run_color", "save"]

DPI = 110
"""Resolution of saved figures [dots per inch]."""
LINE_WIDTH = 1.0
REFERENCE: dict[str, Any] = {"color": "k", "ls": "--", "lw": 1.1}
"""A setpoint or planned trajectory."""
LIMIT: dict[str, Any] = {"color": "tab:red", "ls": ":", "lw": 1.0}
"""A physical limit (declared, scenario or command-line)."""
RANGE: dict[str, Any] = {"color": "0.55", "ls": ":", "lw": 0.7}
"""A verification range (the box the flatness maps were checked in)."""


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def axis_label(name: str, unit: str | None) -> str:
    """``"name [unit]"``; ``"name [-]"`` when the signal has no unit."""
    return f"{name} [{unit or '-'}]"


def run_color(i: int) -> str:
    """Colour of the i-th run (matplotlib's default cycle; black is kept for references)."""
    return f"C{i % 10}"


def _labelled(ax: Any, label: str) -> bool:
    return label in ax.get_legend_handles_labels()[1]


def draw_reference(ax: Any, t: Any, y: Any, label: str = "setpoint / plan") -> None:
    """The reference ``y(t)`` on ``ax`` (labelled once per axis)."""
    ax.plot(t, y, label=None if _labelled(ax, label) else label, zorder=3, **REFERENCE)


def _hlines(ax: Any, low: float, high: float, label: str, style: dict[str, Any]) -> None:
    for b in (low, high):
        if b is not None and math.isfinite(float(b)):
            ax.axhline(float(b), label=None if _labelled(ax, label) else label, **style)


def draw_limits(ax: Any, low: float, high: float, label: str = "limit") -> None:
    """The finite sides of the limit ``[low, high]`` on ``ax``."""
    _hlines(ax, low, high, label, LIMIT)


def draw_range(ax: Any, low: float, high: float, label: str = "verified range") -> None:
    """The finite sides of a verification range on ``ax``."""
    _hlines(ax, low, high, label, RANGE)


def save(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` as PNG to ``path`` (whole or not at all; its folder made when missing, as ``--out`` makes
    its own) and close it; returns the path."""
    from flatmpc.errors import FileError
    from flatmpc.simulation.files import atomic_write

    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FileError(f"cannot make the folder {str(p.parent)!r} for {p.name!r}: {exc.strerror or exc}. Give "
                        "another path.") from exc
    fig.tight_layout()
    atomic_write(p, lambda fh: fig.savefig(fh, format="png", dpi=DPI))
    pyplot().close(fig)
    return p
