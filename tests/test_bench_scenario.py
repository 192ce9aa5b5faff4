"""The bench's scenario (``BenchOptions.scenario``, ``flatmpc bench --scenario``) and targets measured
on the scenario they are stated for (``Target.scenario``, :func:`flatmpc.bench.targets.target_specs`).

Short runs only (60-200 steps, one timed repeat, a few configurations).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flatmpc.bench import (
    DEFAULT_TARGETS,
    BenchOptions,
    ScalingOptions,
    expand_specs,
    run_bench,
    run_scaling,
    suite_specs,
)
from flatmpc.bench.targets import STEP_TARGETS, target_specs
from flatmpc.cli import main
from flatmpc.errors import ConfigurationError, UnknownOptionError

SHORT = ["--steps", "200", "--repeat", "1", "--warmup", "20"]
SYSTEM = Path(__file__).resolve().parent / "bench_flat_system.py"
UNC = "Quarter car unconstrained (mpc-df): median <= 3 us"
BOX = "Quarter car, box active >= 50 %, default backend: median <= 8 us"
PROX = "Quarter car, box active >= 50 %, ProxSuite: median <= 12 us"
QC_SCENARIOS = ["default", "highway_bump"]


def _named(rep) -> dict:
    return {t.target.name: t for t in rep.targets}


@pytest.fixture(scope="module")
def slow_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tests' flat system with a named scenario ``slow`` (Ts = 0.02 s instead of its own)."""
    path = tmp_path_factory.mktemp("model") / "bench_flat_slow.py"
    path.write_text(SYSTEM.read_text() + (
        "\n\ndef scenarios() -> dict:\n"
        "    \"\"\"The same regulation with a longer sample time.\"\"\"\n"
        "    from dataclasses import replace\n\n"
        "    return {\"slow\": replace(scenario(), Ts=0.02)}\n"
    ))
    return path


def test_option_is_validated_against_the_model(slow_model: Path) -> None:
    with pytest.raises(UnknownOptionError) as exc:
        BenchOptions(scenario="no_such_scenario")
    assert "no_such_scenario" in str(exc.value) and all(n in str(exc.value) for n in QC_SCENARIOS)
    with pytest.raises(ConfigurationError):
        BenchOptions(scenario="")
    with pytest.raises(UnknownOptionError, match="slow"):
        BenchOptions(model=str(slow_model), scenario="highway_bump")  # the quarter car's, not this model's
    assert BenchOptions(model=str(slow_model), scenario="slow").scenario == "slow"
    with pytest.raises(UnknownOptionError):
        ScalingOptions(scenario="no_such_scenario")


def test_scenario_reaches_the_experiment_and_rows_still_override(slow_model: Path) -> None:
    rep = run_bench(["dfff", "dfff@scenario=default"], model=str(slow_model), scenario="slow", steps=60, repeat=1,
                    warmup=5)
    assert rep.passed and rep.scenario == "slow" and rep.Ts == pytest.approx(0.02)
    assert rep.row("dfff").scenario == "slow" and rep.row("dfff@scenario=default").scenario == "default"
    assert rep.row("dfff").figures != rep.row("dfff@scenario=default").figures
    assert rep.table().splitlines()[0].startswith("bench_flat_slow: scenario 'slow', ")
    base = run_bench(["dfff"], model=str(slow_model), steps=60, repeat=1, warmup=5)
    assert base.scenario == "default" and base.Ts < 0.02  # without the option: scenario()
    assert base.row("dfff").figures == rep.row("dfff@scenario=default").figures


def test_cli_scenario_flag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "out.json"
    assert main(["bench", "--scenario", "default", "--controllers", "mpc-df", *SHORT, "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "quarter_car: scenario 'default' (the model's scenario()), road 'paper'" in out
    doc = json.loads(path.read_text())
    assert (doc["scenario"], doc["road"], doc["options"]["scenario"]) == ("default", "paper", "default")
    assert doc["rows"][0]["scenario"] == "default"
    assert doc["targets"] == []  # the project's targets: benchmarks/bench_controllers.py


def test_cli_unknown_scenario_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    for extra in ([], ["--scaling"]):
        assert main(["bench", "--scenario", "no_such_scenario", "--controllers", "passive", *SHORT, *extra]) == 2
        err = capsys.readouterr().err
        assert "no_such_scenario" in err and all(n in err for n in QC_SCENARIOS), err


def test_targets_pick_the_rows_on_their_scenario() -> None:
    # bench scenario highway_bump: "mpc-df" runs the limited controller there, the target takes the paper row
    rep = run_bench(["mpc-df", "mpc-df@scenario=default"], steps=200, repeat=1, warmup=20, targets=DEFAULT_TARGETS)
    assert rep.scenario == "highway_bump"
    t = _named(rep)
    assert t[UNC].row == "mpc-df@scenario=default"
    assert t[UNC].value == pytest.approx(rep.row("mpc-df@scenario=default").step.median)
    assert t[UNC].value != pytest.approx(rep.row("mpc-df").step.median)
    for name in (BOX, PROX):  # no binding row on the paper scenario: n/a, naming the row it needs
        assert t[name].met is None and t[name].value is None
        assert "mpc-df@box=binding@scenario=default" in t[name].note, t[name].note
    assert t[DEFAULT_TARGETS[0].name].row == "mpc-df@scenario=default"  # a whole-step target: the paper scenario


def test_targets_na_without_a_row_on_their_scenario_or_road() -> None:
    rep = run_bench(["mpc-df"], steps=200, repeat=1, warmup=20, targets=DEFAULT_TARGETS)  # highway_bump only
    t = _named(rep)
    assert t[UNC].met is None and "mpc-df@scenario=default" in t[UNC].note
    nl = t["Nonlinear model MPC-DF (Np = 5): median <= 8 us"]
    assert nl.met is None and "flexible_joint" in nl.note
    assert t[BOX].met is None
    first = {}
    for r in rep.targets:  # the first target of each quantity: the whole-step one, on the fastest configuration
        first.setdefault(r.target.quantity, r)
    assert first["speedup"].met is None and "not measured" in first["speedup"].note
    assert first["median"].met is None and "scenario 'default'" in first["median"].note
    # the paper scenario on another road is not the paper scenario
    rep = run_bench(["mpc-df"], scenario="default", road="bump", steps=100, repeat=1, warmup=10,
                    targets=DEFAULT_TARGETS)
    t = _named(rep)
    assert t[UNC].met is None and "--road" in t[UNC].note
    rep = run_bench(["mpc-df"], scenario="default", steps=100, repeat=1, warmup=10, targets=DEFAULT_TARGETS)
    unc = _named(rep)[UNC]
    assert unc.row == "mpc-df" and unc.value == pytest.approx(rep.row("mpc-df").step.median)


def test_speedup_against_nmpc_ipopt_of_the_same_scenario() -> None:
    rep = run_bench(["passive", "passive@scenario=default", "nmpc-ipopt@scenario=default"], steps=100, repeat=1,
                    warmup=10)
    assert rep.row("passive").speedup_vs_ipopt is None  # its scenario (highway_bump) has no nmpc-ipopt row
    assert rep.row("passive@scenario=default").speedup_vs_ipopt is not None


def test_suite_adds_the_target_rows_once() -> None:
    targets = (*DEFAULT_TARGETS, *STEP_TARGETS)
    extra = target_specs(targets, "quarter_car", "highway_bump", QC_SCENARIOS)
    labels = [s.label for s in extra]
    assert {"mpc-df@scenario=default", "mpc-df@box=binding@scenario=default",
            "mpc-df@box=binding@scenario=default@solver=proxsuite", "mpc-df@fast_mode=buffer@scenario=default",
            "nmpc-ipopt@scenario=default"} == set(labels)
    assert len(labels) == len(set(labels))
    assert target_specs(targets, "quarter_car", "default", QC_SCENARIOS) == []  # --scenario default: no extra rows
    assert target_specs(targets, "flexible_joint", "default", ["default"]) == []
    suite = [s.label for s in suite_specs()[0]]
    specs, _ = expand_specs("suite", extra)
    assert [s.label for s in specs] == suite + labels
    specs, _ = expand_specs("suite,mpc-df@scenario=default", extra)  # named explicitly too: still once
    got = [s.label for s in specs]
    assert got.count("mpc-df@scenario=default") == 1 and set(labels) <= set(got)
    assert [s.label for s in expand_specs("mpc-df", extra)[0]] == ["mpc-df"]  # only the suite adds them


def test_scaling_names_its_scenario() -> None:
    rep = run_scaling(scenario="default", horizons=(5,), steps=60, warmup=10, controllers=("mpc-df",))
    assert rep.passed and rep.scenario == "default" and rep.as_dict()["scenario"] == "default"
    assert rep.table().splitlines()[0].startswith("quarter_car: scenario 'default'")


def test_reference_of_another_scenario_is_refused(tmp_path: Path) -> None:
    rep = run_bench(["passive"], steps=60, repeat=1, warmup=5)
    doc = rep.as_dict()
    assert run_bench(["passive"], steps=60, repeat=1, warmup=5, reference=doc).passed
    doc["scenario"] = "default"
    with pytest.raises(ConfigurationError, match="scenario 'default'"):
        run_bench(["passive"], steps=60, repeat=1, warmup=5, reference=doc)


def test_suite_box_qp_rows_are_skipped_with_the_reason_where_limits_give_qp_rows():
    """highway_bump's limits give MPC-DF QP rows, which flatmpc's box QP does not solve: the suite skips its
    rows with the reason (the default 'flatmpc bench' stopped at the first one); a row named by the user keeps
    the error, and a scenario without limits keeps the rows."""
    from flatmpc import Experiment
    from flatmpc.bench.runner import _drop_box_only_rows
    from flatmpc.compiled.codegen import find_compiler

    if find_compiler()[0] is None:
        pytest.skip("no C compiler: the suite has no boxqp rows")
    specs, skipped = expand_specs("suite")
    boxqp = [s.label for s in specs if s.kwargs.get("solver") == "boxqp"]
    assert boxqp
    limited = Experiment.from_model("quarter_car", scenario="highway_bump", duration=0.1)
    kept, why = _drop_box_only_rows("suite", specs, skipped, limited)
    assert not [s for s in kept if s.kwargs.get("solver") == "boxqp"]
    assert {label for label, _ in why} >= set(boxqp)
    assert all("box-only QPs" in r for label, r in why if label in boxqp)
    named, _ = expand_specs(boxqp[0])  # asked for by name (alone, or beside the suite): kept, its error stands
    assert _drop_box_only_rows(boxqp[0], named, [], limited)[0] == named
    assert boxqp[0] in {s.label for s in _drop_box_only_rows(f"suite,{boxqp[0]}", specs, [], limited)[0]}
    free = Experiment.from_model("quarter_car", scenario="default", duration=0.1)
    assert _drop_box_only_rows("suite", specs, skipped, free)[0] == specs
