"""Sweep plots: units on every axis, and a tracking sweep ranked by its tracking error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import flatmpc
import flatmpc.sweep.plots as plots


def test_column_units_of_a_model() -> None:
    units = plots.column_units(flatmpc.load_model("flexible_joint").system)
    assert units["theta_error_rms"] == "rad" and units["motor_torque_rms"] == "N m"
    assert units["link_angle_peak"] == "rad" and units["actuator_energy"] == "J"


def test_a_tracking_sweep_is_plotted_over_its_errors_with_units(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    n = 12
    table = pd.DataFrame({
        "controller": ["mpc-df"] * (n // 2) + ["dfff"] * (n // 2), "outcome": ["completed"] * n,
        "link_angle_rms": 1.0 + rng.random(n), "theta_error_rms": 1e-2 * rng.random(n),
        "motor_torque_rms": rng.random(n), "J": 10.0 + rng.random(n),
    })
    seen: dict[str, object] = {}
    real_pareto, real_dist = plots.plot_pareto, plots.plot_distributions

    def pareto(*a, **k):  # type: ignore[no-untyped-def]
        ax = real_pareto(*a, **k)
        seen["x"], seen["y"] = ax.get_xlabel(), ax.get_ylabel()
        return ax

    def dist(table, metrics, **k):  # type: ignore[no-untyped-def]
        seen["metrics"] = list(metrics)
        fig = real_dist(table, metrics, **k)
        seen["ylabels"] = [ax.get_ylabel() for ax in fig.axes]
        return fig

    monkeypatch.setattr(plots, "plot_pareto", pareto)
    monkeypatch.setattr(plots, "plot_distributions", dist)
    units = plots.column_units(flatmpc.load_model("flexible_joint").system)
    paths = plots.write_plots(table, tmp_path, units=units)
    assert [p.name for p in paths] == ["pareto.png", "distributions.png"] and all(p.is_file() for p in paths)
    assert seen["metrics"] == ["theta_error_rms"]  # the tracking error, not the absolute link angle
    assert seen["x"] == "theta_error_rms [rad]" and seen["ylabels"] == ["theta_error_rms [rad]"]
    assert seen["y"].startswith("J")  # one tracked output: its error against the closed-loop cost, not itself
    paths = plots.write_plots(table.drop(columns=["J"]), tmp_path / "no_cost", units=units)
    assert [p.name for p in paths] == ["distributions.png"]  # a front over one objective is its minimum
