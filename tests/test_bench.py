"""The benchmark harness (flatmpc.bench, ``flatmpc bench``): schema, correctness check, usage errors.

Kept short (a 200-step slice of the paper scenario, one timed run): the recorded full runs are in
``benchmarks/results/`` (see ``benchmarks/README.md``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from flatmpc.bench import (
    BenchOptions,
    CaseSpec,
    StepStats,
    compare_figures,
    expand_specs,
    reference_spec,
    run_bench,
    run_scaling,
    suite_specs,
)
from flatmpc.cli import main
from flatmpc.errors import ConfigurationError, UnknownOptionError

SHORT = ["--steps", "200", "--repeat", "1", "--warmup", "20"]
STEP_KEYS = {"median", "p90", "p99", "max", "mean", "share_over_deadline", "deadline", "n"}


@pytest.fixture(scope="module")
def short_bench(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict, Path]:
    """``flatmpc bench`` on mpc-df, dfff and passive, 200 steps: (exit code, JSON, path)."""
    path = tmp_path_factory.mktemp("bench") / "out.json"
    rc = main(["bench", "--controllers", "mpc-df,dfff,passive", *SHORT, "--json", str(path)])
    return rc, json.loads(path.read_text()), path


def test_cli_short_bench_schema_and_checks(short_bench: tuple[int, dict, Path]) -> None:
    rc, doc, _ = short_bench
    assert rc == 0
    assert doc["schema"] == "flatmpc-bench/1" and doc["kind"] == "controllers"
    # bench runs the quarter car's engineering scenario by default (models/quarter_car.py COMMAND_SCENARIOS)
    assert (doc["model"], doc["road"], doc["steps"], doc["repeat"], doc["warmup"]) == ("quarter_car", "bump", 200, 1,
                                                                                        20)
    assert doc["deadline_s"] == pytest.approx(0.005) and doc["Ts_s"] == pytest.approx(0.005)
    m = doc["machine"]
    for key in ("cpu_model", "logical_cpus", "usable_cpus", "python", "packages", "fast_mode_auto", "c_compiler"):
        assert key in m, key
    assert {"casadi", "proxsuite", "qpsolvers", "daqp", "numpy"} <= set(m["packages"])
    assert [r["label"] for r in doc["rows"]] == ["mpc-df", "dfff", "passive"]
    for r in doc["rows"]:
        st = r["step_time_s"]
        assert set(st) == STEP_KEYS
        assert st["n"] == 180  # 200 steps minus 20 warm-up, one timed run
        assert 0 < st["median"] <= st["p90"] <= st["p99"] <= st["max"]
        assert 0.0 <= st["share_over_deadline"] <= 1.0
        assert len(r["repeat_medians_s"]) == 1
        assert r["check"]["passed"] is True and r["check"]["messages"] == []
        assert r["check"]["repeat_diff"] <= 1e-9
        assert "chassis_acceleration.peak" in r["figures"] and r["figure_units"]["chassis_acceleration.peak"] == "m/s^2"
    mpc = doc["rows"][0]
    assert set(mpc["breakdown_s"]) >= {"map", "g_update", "solve", "input_map", "other"}
    assert mpc["solver_time_s"] is not None and mpc["qp_calls"] is not None
    assert doc["rows"][2]["breakdown_s"] is None and doc["rows"][2]["solver_time_s"] is None
    # no nmpc-ipopt in this run: no speed-up; flatmpc bench reports no project targets
    assert all(r["speedup_vs_nmpc_ipopt"] is None for r in doc["rows"])
    assert doc["targets"] == []
    assert doc["scenario"] == "highway_bump" and all(r["scenario"] == "highway_bump" for r in doc["rows"])
    assert doc["passed"] is True


def test_perturbed_reference_fails_the_check(short_bench: tuple[int, dict, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    _, doc, _ = short_bench
    ref = json.loads(json.dumps(doc))
    row = next(r for r in ref["rows"] if r["label"] == "mpc-df")
    row["figures"]["chassis_acceleration.rms"] *= 1.001  # 1e-3 off: ten times the 1e-4 tolerance
    bad = tmp_path / "perturbed.json"
    bad.write_text(json.dumps(ref))
    rc = main(["bench", "--controllers", "mpc-df,passive", *SHORT, "--reference", str(bad)])
    out = capsys.readouterr().out
    assert rc == 1
    assert "FAILED (external)" in out and "external reference" in out
    # the unperturbed file is reproduced
    good = tmp_path / "same.json"
    good.write_text(json.dumps(doc))
    assert main(["bench", "--controllers", "passive", *SHORT, "--reference", str(good)]) == 0


def test_wrong_configuration_fails_against_its_reference() -> None:
    # ProxSuite with eps_abs = 0.1 on the two-link arm (where MPC-DF's QP does the regulation): as
    # fast as the default, visibly not the same control (elbow torque peak off by ~30 %).
    every = "@unconstrained_fast_path=false" if _has_fast_path_option() else ""
    wrong = f"mpc-df@solver=proxsuite{every}@eps_abs=0.1"
    rep = run_bench([wrong, "mpc-df@solver=daqp" + every], model="two_link_arm", steps=200, repeat=1, warmup=20)
    bad, good = rep.rows
    assert bad.check.reference == "mpc-df" and "mpc-df" in rep.references  # reference run untimed
    assert not bad.check.passed and bad.check.reference_diff > 1e-2 and "reference" in bad.check.failed
    assert "differs from mpc-df" in " ".join(bad.check.messages)
    assert good.check.passed and good.check.reference_diff <= 1e-4
    assert not rep.passed and rep.failures() == [bad]
    assert "FAILED" in rep.table()


def _has_fast_path_option() -> bool:
    import dataclasses

    from flatmpc.controllers.mpc_df import MPCDFOptions

    return "unconstrained_fast_path" in {f.name for f in dataclasses.fields(MPCDFOptions)}


def test_unknown_controller_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--controllers", "mpc-df,no-such-controller", *SHORT]) == 2
    err = capsys.readouterr().err
    assert "no-such-controller" in err and "nmpc-ipopt" in err


def test_unknown_controller_option_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--controllers", "passive@no_such_option=1", *SHORT]) == 2
    assert "no_such_option" in capsys.readouterr().err


def test_case_specs_and_references() -> None:
    s = CaseSpec.parse("mpc-df@solver=qpsolvers:osqp@eps_abs=1e-06@warm_start=false@Np=10")
    assert s.kwargs == {"solver": "qpsolvers:osqp", "eps_abs": 1e-6, "warm_start": False, "Np": 10}
    assert s.label == "mpc-df@Np=10@eps_abs=1e-06@solver=qpsolvers:osqp@warm_start=false"
    assert CaseSpec.parse(s.label) == s
    ref, tol = reference_spec(s)
    assert (ref.label, tol) == ("mpc-df@Np=10", "backend_rtol")
    assert reference_spec(CaseSpec.parse("nmpc-sqp@Np=20@max_sqp_iter=3"))[0].label == "nmpc-ipopt@Np=20"
    assert reference_spec(CaseSpec("passive")) == (CaseSpec("passive"), "repeat_rtol")
    with pytest.raises(ConfigurationError):
        CaseSpec.parse("mpc-df@solver")
    with pytest.raises(ConfigurationError):
        expand_specs("mpc-df,mpc-df")
    with pytest.raises(UnknownOptionError):
        expand_specs(["mpc-dff"])
    specs, _ = suite_specs()
    labels = [x.label for x in specs]
    assert {"mpc-df", "mpc-df@fast_mode=buffer", "nmpc-ipopt", "nmpc-sqp", "dfff"} <= set(labels)
    assert any("solver=daqp" in lab for lab in labels) and any("solver=qpsolvers:" in lab for lab in labels)
    assert len(set(labels)) == len(labels)


def test_step_stats_and_figure_comparison() -> None:
    t = np.arange(1, 101, dtype=float) * 1e-6  # 1 .. 100 us
    st = StepStats.of(t, budget=90.5e-6)
    assert st.median == pytest.approx(50.5e-6) and st.max == pytest.approx(100e-6)
    assert st.p90 == pytest.approx(np.percentile(t, 90)) and st.p99 == pytest.approx(np.percentile(t, 99))
    assert st.mean == pytest.approx(50.5e-6) and st.n == 100 and st.over_budget == pytest.approx(0.10)
    assert math.isnan(StepStats.of(np.array([]), 1.0).median)
    units = {"a.peak": "m", "b.peak": "m", "f.peak": "N"}
    ref = {"a.peak": 0.1, "b.peak": 1e-9, "f.peak": 100.0}
    # b is ~0: compared on 1e-2 * 0.1 m, so a 1e-9 m change passes; a 1e-3 relative change of a fails
    assert compare_figures({**ref, "b.peak": 2e-9}, ref, units, 1e-4, 1e-2).passed
    c = compare_figures({**ref, "a.peak": 0.1001}, ref, units, 1e-4, 1e-2)
    assert not c.passed and c.worst == "a.peak" and c.max_diff == pytest.approx(1e-3)
    assert not compare_figures({"a.peak": 0.1}, ref, units, 1e-4, 1e-2).passed  # missing figures


def test_options_are_validated() -> None:
    with pytest.raises(ConfigurationError):
        BenchOptions(steps=100, warmup=100)
    with pytest.raises(ConfigurationError):
        BenchOptions(repeat=0)
    with pytest.raises(ConfigurationError):
        BenchOptions(deadline=-1.0)
    with pytest.raises(UnknownOptionError):
        run_bench(["passive"], stepz=10)
    with pytest.raises(ConfigurationError):
        run_bench(["passive"], BenchOptions(), steps=10)


@pytest.mark.slow
def test_scaling_smoke(tmp_path: Path) -> None:
    rep = run_scaling(horizons=(5, 10), steps=60, warmup=10, controllers=("mpc-df", "nmpc-sqp"))
    assert rep.passed
    assert [(p.label, p.Np) for p in rep.points] == [("mpc-df", 5), ("nmpc-sqp", 5), ("mpc-df", 10), ("nmpc-sqp", 10)]
    assert rep.point("mpc-df", 10).n_qp_variables == 10
    assert "Np=10" in rep.table()
    doc = json.loads(rep.write_json(tmp_path / "s.json").read_text())
    assert doc["schema"] == "flatmpc-bench-scaling/1" and len(doc["points"]) == 4
    assert rep.plot(tmp_path / "s.png").stat().st_size > 1000


def test_bench_report_plot_writes_a_png(tmp_path) -> None:
    rep = run_bench(["passive"], model="two_link_arm", steps=40, repeat=1, warmup=5)
    out = rep.plot(tmp_path / "sub" / "bench.png")
    assert out == tmp_path / "sub" / "bench.png" and out.stat().st_size > 1000


def test_a_fast_row_with_a_much_worse_closed_loop_is_noted() -> None:
    """MPC-DF with its v box shrunk to +-0.05 on the two-link arm barely acts (its own check passes: no other
    MPC-DF row to disagree with): J 7.3 times NMPC-IPOPT's on the same problem, said under the table."""
    rep = run_bench(["mpc-df@v_min=-0.05@v_max=0.05", "nmpc-ipopt"], model="two_link_arm", steps=100, repeat=1,
                    warmup=5)
    slow, ipopt = rep.rows
    assert slow.ipopt_cost == pytest.approx(ipopt.cost) and slow.cost > 1.5 * ipopt.cost
    notes = [ln for ln in rep.table().splitlines() if ln.startswith("note:")]
    assert len(notes) == 1 and "times nmpc-ipopt's" in notes[0] and slow.label in notes[0], notes
    assert slow.as_dict()["nmpc_ipopt_cost"] == pytest.approx(ipopt.cost)


def test_a_row_whose_loop_is_partly_another_is_noted() -> None:
    """Fallbacks or replaced inputs beyond 10 % of run 0's steps (the share simulate and compare fail at) are noted;
    the row's check fails only from half on."""
    from flatmpc.bench.report import partial_loop_note

    assert partial_loop_note("mpc-df", {"OK": 95, "FALLBACK": 5}, 0) is None
    note = partial_loop_note("mpc-df", {"OK": 76, "SATURATED": 24}, 24)
    assert note is not None
    assert note.startswith("mpc-df applied a safe or last input instead of its own on 24 of its 100")
    fb = partial_loop_note("nmpc-sqp", {"OK": 68, "FALLBACK": 32}, 3)
    assert fb is not None and fb.startswith("nmpc-sqp fell back on 32 of its 100 steps in run 0 (32 %)")
