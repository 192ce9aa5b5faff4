"""``flatmpc compare`` and :func:`flatmpc.compare.compare`: short runs, files, errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from flatmpc.cli import main
from flatmpc.compare import compare
from flatmpc.controllers.registry import controller_names
from flatmpc.errors import ConfigurationError, UnknownOptionError


@pytest.mark.slow  # over 4 s: the default run stays within its 3 minutes
def test_cli_smoke_writes_table_json_csv_png(tmp_path, capsys):
    rc = main(["compare", "--controllers", "mpc-df,nmpc-ipopt,nmpc-sqp,passive", "--road", "paper",
               "--duration", "0.25", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0
    for row in ("peak chassis_displacement", "rms tire_deflection", "Wk-rms chassis_acceleration",
                "peak actuator_force", "closed-loop cost J", "step time p99", "steps over 5 ms budget"):
        assert row in out
    data = json.loads((tmp_path / "compare_quarter_car_paper.json").read_text())
    runs = {r["controller"]: r for r in data["controllers"]}
    assert list(runs) == ["mpc-df", "nmpc-ipopt", "nmpc-sqp", "passive"]
    assert all(r["n_steps"] == 50 and not r["diverged"] for r in runs.values())
    assert runs["passive"]["metrics"]["quantities"]["actuator_force"]["peak"] == 0.0
    # NMPC and MPC-DF solve the same problem: their closed-loop costs are close, passive's is not
    J = {k: r["closed_loop_cost"] for k, r in runs.items()}
    assert J["nmpc-ipopt"] == pytest.approx(J["mpc-df"], rel=0.02)
    assert J["nmpc-sqp"] == pytest.approx(J["nmpc-ipopt"], rel=1e-3)
    assert J["passive"] > 2 * J["mpc-df"]
    with (tmp_path / "compare_quarter_car_paper.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["metric", "unit", "mpc-df", "nmpc-ipopt", "nmpc-sqp", "passive"]
    med = next(r for r in rows if r[0] == "step time median")
    assert all(float(v) > 0 for v in med[2:])
    png = tmp_path / "compare_quarter_car_paper_trajectories.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_unknown_controller_exits_2_with_valid_list(capsys):
    rc = main(["compare", "--controllers", "mpc-df,nmpc-fatrop", "--duration", "0.05"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "nmpc-fatrop" in err
    for name in controller_names():
        assert name in err


def test_compare_other_model_without_disturbance():
    """--model works for a bundled model with nd = 0 (no road): NMPC and MPC-DF on its scenario."""
    res = compare("flexible_joint", ["mpc-df", "nmpc-sqp"], duration=0.1)
    assert res.road == "zero" and [r.name for r in res.runs] == ["mpc-df", "nmpc-sqp"]
    for r in res.runs:
        assert not r.diverged and r.result.n_steps == 20 and np.isfinite(r.cost)
        assert r.status_counts["FALLBACK"] == 0
    assert "closed-loop cost J" in res.table()


def test_compare_argument_errors():
    with pytest.raises(UnknownOptionError, match="passive"):
        compare("quarter_car", ["pasive"], duration=0.05)
    with pytest.raises(ConfigurationError, match="each controller once"):
        compare("quarter_car", ["passive", "passive"], duration=0.05)
    with pytest.raises(UnknownOptionError, match="overrides"):
        compare("quarter_car", ["passive"], duration=0.05, overrides={"dfff": {}})


def test_the_header_names_the_horizons_the_overrides_give():
    res = compare("quarter_car", ["mpc-df", "passive"], duration=0.02, overrides={"mpc-df": {"Np": 40}})
    line = next(h for h in res.header if h.startswith("cost:"))
    assert line.endswith("Np = 20 (mpc-df: 40 by the overrides)"), line


def test_the_header_says_a_given_reference_replaces_the_scenarios():
    from flatmpc.references import Setpoint

    res = compare("quarter_car", ["passive"], duration=0.02, reference=Setpoint({"L": 0.0}))
    assert any(h.startswith("reference Setpoint(L=0)") and "replaces the scenario's" in h for h in res.header), \
        res.header


def test_the_plants_integrator_and_substeps_reach_the_runs(capsys):
    """``--substeps`` / ``--integrator`` (what the RK4-stability warning asks for) set the plant's integration,
    and NMPC's prediction takes the same substeps."""
    res = compare("quarter_car", ["passive", "nmpc-ipopt"], duration=0.02, substeps=8)
    assert all(r.result.metadata["substeps"] == 8 for r in res.runs)
    assert main(["compare", "--controllers", "passive", "--duration", "0.02", "--substeps", "8",
                 "--integrator", "rk4"]) == 0
    with pytest.raises(SystemExit) as exc:
        main(["compare", "--controllers", "passive", "--substeps", "0"])
    assert exc.value.code == 2 and "positive integer" in capsys.readouterr().err


def test_the_json_says_how_each_controller_ran(tmp_path):
    """Each run's entry carries its configuration (engine, solver, the held input, where a u-held prediction's
    feedback is re-evaluated): the numbers of two runs with different options are told apart."""
    out = tmp_path / "a"
    rc = main(["compare", "--scenario", "highway_bump", "--controllers", "mpc-df,passive", "--duration", "0.05",
               "--set", "mpc-df.hold_update_along=state", "--no-plots", "--out", str(out)])
    assert rc == 0
    data = json.loads(next(out.glob("*.json")).read_text())
    runs = {r["controller"]: r for r in data["controllers"]}
    how = runs["mpc-df"]["configuration"]
    assert how["engine"] in ("c", "python") and how["solver"] == "daqp" and how["prediction_hold"] == "u"
    assert how["hold_update"] == "state"
    assert "hold_update" not in runs["passive"]["configuration"]

