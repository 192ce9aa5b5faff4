"""The figures a controls engineer reads: setpoint / plan and limits drawn, each signal once, a unit on
every axis, disturbances named as the model names them (``compare``, ``simulate --plot``, ``plan``)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import flatmpc
from flatmpc.cli import main
from flatmpc.compare import compare
from flatmpc.plotting import runs_figure
from flatmpc.plotting.style import pyplot

MOTOR = Path(__file__).resolve().parents[1] / "notebooks" / "models" / "motor_flexible_shaft.py"


def _axes(fig):
    return [ax for ax in fig.axes if ax.get_visible()]


def _labels(fig) -> list[str]:
    return [ax.get_ylabel() for ax in _axes(fig)]


def _has_line(ax, label: str) -> bool:
    return label in ax.get_legend_handles_labels()[1]


def _check_units(fig) -> None:
    labels = _labels(fig)
    assert all(re.fullmatch(r".+ \[.+\]", lab) for lab in labels), labels
    assert len({lab.split(" [")[0] for lab in labels}) == len(labels), labels  # each signal once


def test_compare_figure_draws_limits_and_each_signal_once() -> None:
    res = compare("quarter_car", ["dfff", "passive"], duration=0.5)
    fig = runs_figure([(r.name, r.result) for r in res.runs], maps=res.maps, reference=res.reference,
                      limits=res.limits, profile=res.road)
    try:
        _check_units(fig)
        by_label = {ax.get_ylabel(): ax for ax in _axes(fig)}
        assert "FA [N]" not in by_label and "actuator_force [N]" in by_label  # FA is logged as actuator_force
        assert _has_line(by_label["actuator_force [N]"], "limit")  # the input's +-1.5 kN on its quantity
        assert _has_line(by_label["suspension_deflection [m]"], "limit")
        name = res.maps.system.output_names[0]  # L: a combination of states, its unit not declared
        flat = next(ax for lab, ax in by_label.items() if lab.startswith(f"{name} ["))
        assert _has_line(flat, "setpoint (flat origin)")
        assert "zr [m]" in by_label and "disturbance zr from profile 'bump'" in fig._suptitle.get_text()
    finally:
        pyplot().close(fig)


def test_a_limited_state_has_its_panel_with_its_limits() -> None:
    """Two carts whose soft limit is on a state (w2, the second cart's speed, not a quantity or an output)."""
    res = compare(str(Path(__file__).parent / "models_rows" / "two_carts.py"), ["dfff"], duration=0.2)
    fig = runs_figure([(r.name, r.result) for r in res.runs], maps=res.maps, reference=res.reference,
                      limits=res.limits)
    try:
        _check_units(fig)
        by_label = {ax.get_ylabel(): ax for ax in _axes(fig)}
        assert "w2 [m/s]" in by_label and _has_line(by_label["w2 [m/s]"], "limit"), list(by_label)
        assert "pos1 [m]" in by_label and "w1 [m/s]" not in by_label  # unlimited states stay out
    finally:
        pyplot().close(fig)


def test_a_motor_is_not_a_road_and_its_voltage_is_drawn_once() -> None:
    if not MOTOR.is_file():
        pytest.skip("notebooks/ not in this tree")
    exp = flatmpc.Experiment.from_model(str(MOTOR), duration=0.3)
    result = exp.run("dfff")
    fig = runs_figure([("dfff", result)], maps=exp.maps, limits=exp.limits.names, profile=exp.road_name)
    try:
        _check_units(fig)
        title = fig._suptitle.get_text()
        assert "road" not in title and "(road)" not in " ".join(_labels(fig))
        names = [lab.split(" [")[0] for lab in _labels(fig)]
        assert ("V" in names) != ("voltage" in names) or "voltage" not in result.quantity_names
    finally:
        pyplot().close(fig)


def test_tracking_figure_draws_the_setpoint_on_the_output_once() -> None:
    from flatmpc.references import Setpoint

    step = Setpoint({"h2": [(0.0, 10.0), (20.0, 15.0)]})
    res = compare("two_tank", ["dfff"], duration=40.0, reference=step)
    fig = runs_figure([(r.name, r.result) for r in res.runs], maps=res.maps, reference=res.reference,
                      limits=res.limits)
    try:
        _check_units(fig)
        ax = next(a for a in _axes(fig) if a.get_ylabel() == "h2 [cm]")
        ref = next(line for line in ax.get_lines() if line.get_label() == "setpoint / plan")
        assert np.max(ref.get_ydata()) == pytest.approx(15.0) and np.min(ref.get_ydata()) == pytest.approx(10.0)
        assert "h2_level [cm]" not in _labels(fig)  # the quantity equal to the flat output: drawn as the output
    finally:
        pyplot().close(fig)


def test_simulate_plot_writes_a_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "new" / "folder" / "run.png"  # the folder is made, as --out makes its own
    assert main(["simulate", "--model", "quarter_car", "--controller", "dfff", "--duration", "0.3",
                 "--plot", str(png)]) == 0
    assert f"wrote {png}" in capsys.readouterr().out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["simulate", "--plot", str(tmp_path)]) != 0  # a folder is not a file: refused before any run


def test_plan_figure_one_unit_per_axis_with_the_limit(capsys: pytest.CaptureFixture[str]) -> None:
    from flatmpc.cli.plan import _plan_figure
    from flatmpc.references import plan_point_to_point

    maps = flatmpc.derive_flatness(flatmpc.load_model("flexible_joint").system)
    plan = plan_point_to_point(maps, {"theta": 0.0}, {"theta": 1.0}, 1.0)
    t = np.linspace(plan.t_start, plan.t_end, 51)
    Z, _ = plan.flat(t)
    X, U = plan.state_input(t)
    fig = _plan_figure(t, Z, X, U, maps, {"tau": (-2.0, 2.0)})
    try:
        _check_units(fig)
        by_label = {ax.get_ylabel(): ax for ax in _axes(fig)}
        assert _has_line(by_label["theta [rad]"], "plan") and _has_line(by_label["tau [N m]"], "limit")
        assert any(lab.startswith("link_acceleration") for lab in by_label)  # the quantities too
    finally:
        pyplot().close(fig)
