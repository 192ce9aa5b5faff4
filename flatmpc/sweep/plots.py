"""Plots of a sweep's results table: the Pareto front over weights, per-controller distributions.

Call contract
-------------
* ``pareto_front(table, objectives) -> DataFrame``: the completed rows no other completed row
  of the same controller dominates (every objective <=, one <), all objectives minimized.
* ``plot_pareto(table, x, y, color=..., ax=None) -> Axes``: every completed run as a dot (x
  against y, colored by ``color``), the non-dominated runs over (x, y, color) ringed, per
  controller marker.
* ``plot_distributions(table, metrics, kind="box" | "violin") -> Figure``: one panel per metric,
  one box (or violin) per controller over the completed rows (a Monte Carlo).
* ``write_plots(table, out, units=None) -> list[Path]``: both figures as PNG into ``out``.
* ``column_units(system) -> dict``: the unit of each results column of a model's sweep
  (``<quantity>_peak``/``_rms``, ``<output>_error_peak``/``_rms``, ``comfort_wk_rms``, ``actuator_energy``),
  for the axis labels (``units=``; a column without one is labelled ``[-]``).

Without the suspension objectives in the table, a sweep with a ``[reference]`` is plotted over
its tracking errors (``<output>_error_rms``), not over the outputs' absolute values.

The default objectives are the suspension trade-off: comfort (chassis acceleration RMS), road
holding (tire deflection RMS) and travel (suspension deflection RMS); any numeric columns of the
table work.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError

__all__ = ["DEFAULT_OBJECTIVES", "column_units", "pareto_front", "plot_distributions", "plot_pareto", "write_plots"]

DEFAULT_OBJECTIVES = ("chassis_acceleration_rms", "tire_deflection_rms", "suspension_deflection_rms")
_MARKERS = "osD^v<>ph*"


def column_units(system: Any) -> dict[str, str]:
    """The unit of each results column of a sweep of ``system`` (module docstring)."""
    import casadi as ca

    out: dict[str, str] = {}
    for q in system.quantities:
        out[f"{q.name}_peak"] = out[f"{q.name}_rms"] = q.unit
    for i, name in enumerate(system.output_names):
        y = ca.vertcat(*system.flat_output)[i]
        unit = next((s.unit for s in system.states if ca.is_equal(y, s.symbol, 1)), "")
        out[f"{name}_error_peak"] = out[f"{name}_error_rms"] = unit
    comfort = next((q for q in system.quantities if q.name == "chassis_acceleration"), None)
    if comfort is not None:
        out["comfort_wk_rms"] = comfort.unit
    out["actuator_energy"] = "J"
    return out


def _label(column: str, units: Any) -> str:
    from flatmpc.plotting.style import axis_label

    return axis_label(column, (units or {}).get(column))


def _completed(table: Any, columns: Sequence[str]) -> Any:
    missing = [c for c in columns if c not in table.columns]
    if missing:
        numeric = [c for c in table.columns if table[c].dtype.kind == "f"]
        raise ConfigurationError(
            f"sweep plot: column(s) {', '.join(missing)} not in the results table; numeric columns: "
            f"{', '.join(numeric)}."
        )
    ok = table[table["outcome"] == "completed"] if "outcome" in table.columns else table
    return ok.dropna(subset=list(columns))


def pareto_front(table: Any, objectives: Sequence[str] = DEFAULT_OBJECTIVES) -> Any:
    """The non-dominated completed rows per controller (module docstring)."""
    ok = _completed(table, objectives)
    keep = []
    for _, grp in ok.groupby("controller", sort=False):
        vals = grp[list(objectives)].to_numpy(dtype=float)
        for i in range(len(vals)):
            dominated = np.any(np.all(vals <= vals[i], axis=1) & np.any(vals < vals[i], axis=1))
            if not dominated:
                keep.append(grp.index[i])
    return ok.loc[keep]


def plot_pareto(
    table: Any,
    x: str = DEFAULT_OBJECTIVES[0],
    y: str = DEFAULT_OBJECTIVES[1],
    color: str | None = DEFAULT_OBJECTIVES[2],
    ax: Any = None,
    units: Any = None,
) -> Any:
    """Scatter of every completed run with the Pareto front over (x, y, color) ringed (module docstring)."""
    import matplotlib.pyplot as plt

    cols = [x, y] + ([color] if color else [])
    ok = _completed(table, cols)
    front = pareto_front(ok, cols)
    if ax is None:
        _, ax = plt.subplots(figsize=(6.5, 4.5))
    sc = None
    for i, (name, grp) in enumerate(ok.groupby("controller", sort=False)):
        m = _MARKERS[i % len(_MARKERS)]
        sc = ax.scatter(grp[x], grp[y], marker=m, s=22, label=name,
                        **({"c": grp[color], "cmap": "viridis"} if color else {}))
        f = front[front["controller"] == name]
        ax.scatter(f[x], f[y], marker=m, s=80, facecolors="none", edgecolors="red", linewidths=1.0)
    if color and sc is not None:
        ax.figure.colorbar(sc, ax=ax, label=_label(color, units))
    ax.set_xlabel(_label(x, units))
    ax.set_ylabel(_label(y, units))
    ax.set_title(f"Pareto front (red rings) over {', '.join(cols)}")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    return ax


def plot_distributions(table: Any, metrics: Sequence[str] = DEFAULT_OBJECTIVES, kind: str = "box",
                       units: Any = None) -> Any:
    """One panel per metric, one box or violin per controller (module docstring)."""
    import matplotlib.pyplot as plt

    if kind not in ("box", "violin"):
        from flatmpc.errors import UnknownOptionError

        raise UnknownOptionError("distribution plot kind", kind, ("box", "violin"))
    ok = _completed(table, metrics)
    names = list(dict.fromkeys(ok["controller"]))
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.6 * len(metrics), 3.8), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        data = [ok.loc[ok["controller"] == n, metric].to_numpy(dtype=float) for n in names]
        if kind == "box":
            ax.boxplot(data, tick_labels=names)
        else:
            ax.violinplot(data, showmedians=True)
            ax.set_xticks(range(1, len(names) + 1), names)
        ax.set_title(metric, fontsize=9)
        ax.set_ylabel(_label(metric, units), fontsize=8)
        ax.tick_params(axis="x", rotation=30, labelsize=8)
        ax.grid(True, axis="y", alpha=0.3)
    n_runs = {n: int((ok["controller"] == n).sum()) for n in names}
    fig.suptitle("completed runs per controller: " + ", ".join(f"{k} {v}" for k, v in n_runs.items()), fontsize=9)
    fig.tight_layout()
    return fig


def write_plots(table: Any, out: str | Path, metrics: Sequence[str] = DEFAULT_OBJECTIVES,
                units: Any = None) -> list[Path]:
    """``pareto.png`` and ``distributions.png`` in ``out``, axes labelled with ``units`` (column -> unit).

    Metrics missing from the table are skipped; when none is present (a model without the
    suspension quantities) the tracking errors (``*_error_rms``) are used, else the table's first
    three ``*_rms`` columns. A front needs two objectives: a single metric (one tracked output) is
    plotted against the closed-loop cost ``J``, and without ``J`` there is no ``pareto.png``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    present = [m for m in metrics if m in table.columns]
    if not present:  # a tracking sweep: how far from the reference, not where the outputs are
        present = [c for c in table.columns if c.endswith("_error_rms")][:3]
    if not present:  # another model's quantities: its first three RMS columns
        present = [c for c in table.columns if c.endswith("_rms")][:3]
    if not present:
        raise ConfigurationError(f"sweep plot: none of {', '.join(metrics)} is in the results table.")
    # a front needs two objectives: one metric alone (one flat output tracked) is traded against the cost J
    front_axes = present if len(present) > 1 else present + [c for c in ("J",) if c in table.columns
                                                             and table[c].notna().any()]
    paths = []
    if len(front_axes) > 1:  # over one objective a front is its minimum: the distributions say it
        ax = plot_pareto(table, front_axes[0], front_axes[1], front_axes[2] if len(front_axes) > 2 else None,
                         units=units)
        paths.append(out / "pareto.png")
        ax.figure.savefig(paths[-1], dpi=120, bbox_inches="tight")
        plt.close(ax.figure)
    fig = plot_distributions(table, present, units=units)
    paths.append(out / "distributions.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    return paths
