"""The closed-loop trajectory figure of one or several runs (``compare``, ``simulate --plot``).

Call contract
-------------
``plot_runs(runs, path, *, maps=None, reference=None, limits=None, title=None, profile=None) -> Path``;
``runs_figure(...)`` with the same arguments returns the figure instead of saving it.

``runs`` is a sequence of ``(label, SimulationResult)`` of one system. One panel per signal, each
signal once (an input logged as a quantity of the same unit is drawn as that quantity,
:func:`flatmpc.metrics.core.input_aliases`), units on every axis (:mod:`flatmpc.plotting.style`):

* with the ``maps``: each flat output and its setpoint / plan (the ``reference``, a Setpoint or
  FlatTrajectory; without one the flat origin the controllers regulate to);
* every state with a limit (that is not a flat output or a quantity), every quantity, then every
  input that is not a quantity;
* the disturbance channels, named and with units as the model declares them, unless zero over
  every run.

``limits`` (name -> (low, high), e.g. ``Limits.names``) are drawn on the panels of their signals
(an input's on the quantity it is logged as). A quantity equal to a flat output is drawn on the
output's panel. The title names the model, the runs and the disturbance as the model names it,
with the ``profile`` it follows (e.g. the road's name; "no disturbance" when it is zero).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError, FlatMPCError
from flatmpc.plotting.style import axis_label, draw_limits, draw_reference, pyplot, run_color, save

__all__ = ["plot_runs", "runs_figure"]


def _flat_outputs(runs: Sequence[tuple[str, Any]], maps: Any, reference: Any) -> list[tuple[str, str, list, Any]]:
    """(name, unit, [(label, t, y)], (t, y_ref)) per flat output."""
    from flatmpc.metrics.tracking import _output_unit, tracking_errors

    units = {s.name: s.unit for s in maps.system.states}
    out = []
    series = [(lab, np.asarray(r.t, dtype=float), *tracking_errors(r, reference, maps)) for lab, r in runs]
    for i, name in enumerate(maps.system.output_names):
        lines = [(lab, t, y[:, i]) for lab, t, y, _ in series]
        _, t0, _, yref = series[0]
        out.append((name, _output_unit(maps, i, units), lines, (t0, yref[:, i])))
    return out


def plot_runs(runs: Sequence[tuple[str, Any]], path: str | Path, *, maps: Any = None, reference: Any = None,
              limits: Mapping[str, tuple[float, float]] | None = None, title: str | None = None,
              profile: str | None = None) -> Path:
    """The trajectory figure of ``runs`` saved as PNG at ``path`` (module docstring)."""
    return save(runs_figure(runs, maps=maps, reference=reference, limits=limits, title=title, profile=profile), path)


def runs_figure(runs: Sequence[tuple[str, Any]], *, maps: Any = None, reference: Any = None,
                limits: Mapping[str, tuple[float, float]] | None = None, title: str | None = None,
                profile: str | None = None) -> Any:
    """The matplotlib figure of :func:`plot_runs`, not saved (the caller closes it)."""
    from flatmpc.metrics.core import input_aliases

    runs = [(str(lab), r) for lab, r in runs]
    if not runs:
        raise ConfigurationError("plot_runs: no runs to plot. Give at least one (label, SimulationResult).")
    r0 = runs[0][1]
    limits = dict(limits or {})
    aliases = input_aliases(r0)
    quantity_limits = {q: limits[i] for i, q in aliases.items() if i in limits}
    u_units = list(r0.metadata.get("input_units", ())) or [""] * len(r0.input_names)
    d_units = dict(zip(r0.disturbance_names, r0.metadata.get("disturbance_units", ()), strict=False))
    panels: list[tuple[str, Any]] = []  # (axis label, draw(ax))
    as_output: set[str] = set()  # quantities that are a flat output: drawn once, on the output's panel
    ref_label = "setpoint / plan"
    implicit = reference is None
    if implicit and maps is not None:  # regulation: the flat outputs' setpoint is the flat origin
        from flatmpc.references import Setpoint

        reference, ref_label = Setpoint({n: 0.0 for n in maps.system.output_names}), "setpoint (flat origin)"
    outputs: list = []
    if reference is not None and maps is not None:
        try:
            outputs = _flat_outputs(runs, maps, reference)
        except FlatMPCError:
            if not implicit:
                raise  # a flat origin outside the maps' box: no output panels
    if outputs:
        n0 = r0.n_steps
        for _name, unit, lines, _ in outputs:
            y0 = lines[0][2][:n0]
            as_output |= {q for j, (q, qu) in enumerate(zip(r0.quantity_names, r0.quantity_units, strict=True))
                          if qu == unit and n0 and np.allclose(r0.q[:n0, j], y0, rtol=1e-9, atol=0.0)}
        for name, unit, lines, (tr, yr) in outputs:
            def draw(ax: Any, lines: list = lines, tr: Any = tr, yr: Any = yr, name: str = name) -> None:
                for k, (lab, t, y) in enumerate(lines):
                    ax.plot(t, y, color=run_color(k), lw=1.0, label=lab)
                draw_reference(ax, tr, yr, ref_label)
                draw_limits(ax, *limits.get(name, (math.nan, math.nan)))
            panels.append((axis_label(name, unit), draw))

    def series(kind: str, j: int, name: str) -> Any:
        def draw(ax: Any) -> None:
            if kind == "d":  # the same for every run: once, in black
                n = r0.n_steps
                ax.plot(r0.t[:n], np.asarray(r0.d)[:n, 0, j], color="k", lw=1.0)
            for k, (lab, r) in enumerate(runs if kind != "d" else ()):
                n = r.n_steps
                data = r.q[:n, j] if kind == "q" else (r.x[:n, j] if kind == "x" else r.u[:n, j])
                ax.plot(r.t[:n], data, color=run_color(k), lw=1.0, label=lab)
            lo, hi = limits.get(name, quantity_limits.get(name, (math.nan, math.nan)))
            draw_limits(ax, lo, hi)
        return draw

    x_units = list(r0.metadata.get("state_units", ())) or [""] * len(r0.state_names)
    drawn = {name for name, *_ in outputs} | set(r0.quantity_names)
    for j, name in enumerate(r0.state_names):  # a limited state: its own panel, with its limits
        if name in limits and name not in drawn:
            panels.append((axis_label(name, x_units[j]), series("x", j, name)))
    for j, (name, unit) in enumerate(zip(r0.quantity_names, r0.quantity_units, strict=True)):
        if name not in as_output:
            panels.append((axis_label(name, unit), series("q", j, name)))
    for j, name in enumerate(r0.input_names):
        if name not in aliases and name not in r0.quantity_names:
            panels.append((axis_label(name, u_units[j]), series("u", j, name)))
    moving = [j for j, _ in enumerate(r0.disturbance_names)
              if any(np.any(np.asarray(r.d)[:, 0, j] != 0) for _, r in runs)]
    for j in moving:
        name = r0.disturbance_names[j]
        panels.append((axis_label(name, d_units.get(name, "")), series("d", j, name)))
    plt = pyplot()
    ncol = 2 if len(panels) > 3 else 1
    nrow = math.ceil(len(panels) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(7 * ncol, 2.3 * nrow), sharex=True, squeeze=False)
    for ax, (label, draw) in zip(axes.flat, panels, strict=False):
        draw(ax)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(True, lw=0.3)
        handles, names = ax.get_legend_handles_labels()
        if len(runs) == 1 and len(names) > 1:  # one run: the legend names the reference and limits only
            keep = [(h, n) for h, n in zip(handles, names, strict=True) if n != runs[0][0]]
            if keep:
                ax.legend([h for h, _ in keep], [n for _, n in keep], fontsize=7)
        elif any(n == "limit" or n.startswith("setpoint") for n in names):
            ax.legend(fontsize=7, ncol=min(4, len(names)))
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for c in range(ncol):  # the lowest panel of each column carries the time axis
        rows = [r for r in range(nrow) if r * ncol + c < len(panels)]
        if rows:
            axes[rows[-1], c].set_xlabel("t [s]")
            axes[rows[-1], c].xaxis.set_tick_params(labelbottom=True)
    if len(runs) > 1:
        axes.flat[0].legend(fontsize=7, ncol=min(5, len(runs) + 2))
    if title is None:
        dist = ", ".join(r0.disturbance_names[j] for j in moving)
        title = (f"{r0.system_name}: {', '.join(lab for lab, _ in runs)}; "
                 + (f"disturbance {dist}" + (f" from profile {profile!r}" if profile else "") if moving
                    else "no disturbance"))
    fig.suptitle(title, fontsize=10)
    return fig
