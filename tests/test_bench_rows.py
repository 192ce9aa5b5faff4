"""Bench rows that bind, state their hold and time the inner loop (flatmpc.bench.specs/rows/qp_cases).

Run on the tests' own flat system (``tests/bench_flat_system.py``: nonlinear state map, start at
p = 0.8 away from the origin), short runs with one timed repeat.
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flatmpc.bench import (
    BenchOptions,
    CaseSpec,
    binding_bounds,
    record_qp_sequence,
    reference_spec,
    replay_qp_sequence,
    run_bench,
    suite_specs,
)
from flatmpc.bench.checks import check_case
from flatmpc.compare import DEFAULT_INPUT_HOLD, compare
from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.experiment import Experiment
from flatmpc.qp.factory import DEFAULT_SOLVER

SYSTEM = Path(__file__).resolve().parent / "bench_flat_system.py"


def test_row_keys_are_not_factory_arguments_and_survive_the_reference() -> None:
    s = CaseSpec.parse("mpc-df@solver=daqp@box=binding@hold=inner_loop@Np=8")
    assert s.kwargs == {"solver": "daqp", "Np": 8}
    assert s.row == {"box": "binding", "hold": "inner_loop"}
    ref, tol = reference_spec(s)
    assert (ref.label, tol) == ("mpc-df@Np=8@box=binding@hold=inner_loop", "backend_rtol")
    with pytest.raises(UnknownOptionError):
        CaseSpec.parse("mpc-df@hold=foh")
    with pytest.raises(UnknownOptionError):
        CaseSpec.parse("mpc-df@box=tight")
    with pytest.raises(ConfigurationError):
        CaseSpec.parse("dfff@box=binding")  # only MPC-DF has a box
    with pytest.raises(ConfigurationError):
        CaseSpec.parse("mpc-df@box=binding@v_max=3")  # the bench sets the limits
    labels = {x.label for x in suite_specs()[0]}
    # MPC-DF's default solver is "auto" (boxqp or DAQP by the problem): a binding row for every named backend
    assert {"mpc-df@box=binding", "mpc-df@box=binding@solver=proxsuite", f"mpc-df@box=binding@solver={DEFAULT_SOLVER}",
            "mpc-df@box=binding@engine=python", "mpc-df@hold=inner_loop", "dfff@hold=inner_loop"} <= labels


def test_bench_and_compare_share_the_default_hold() -> None:
    assert BenchOptions().input_hold == DEFAULT_INPUT_HOLD
    assert inspect.signature(compare).parameters["input_hold"].default == DEFAULT_INPUT_HOLD
    assert BenchOptions(input_hold="inner_loop").input_hold == "inner_loop"
    with pytest.raises(UnknownOptionError):
        BenchOptions(input_hold="foh")
    with pytest.raises(ConfigurationError):
        BenchOptions(box_share=1.0)


@pytest.fixture(scope="module")
def rows_report(tmp_path_factory: pytest.TempPathFactory) -> tuple:
    rep = run_bench(["mpc-df@box=binding", "mpc-df@box=binding@solver=daqp", "mpc-df@hold=inner_loop", "mpc-df"],
                    model=str(SYSTEM), steps=120, repeat=1, warmup=10)
    path = rep.write_json(tmp_path_factory.mktemp("rows") / "rows.json")
    return rep, json.loads(path.read_text())


def test_binding_rows_bind_and_pass_against_the_default_backend(rows_report: tuple) -> None:
    rep, doc = rows_report
    assert rep.passed, rep.table()
    bind, daqp = rep.row("mpc-df@box=binding"), rep.row("mpc-df@box=binding@solver=daqp")
    for r in (bind, daqp):
        assert r.box_share is not None and r.box_share >= 0.5
        assert r.qp_calls is not None and r.qp_calls >= 0.5 * 120
    assert daqp.check.reference == "mpc-df@box=binding" and daqp.check.reference_diff <= 1e-4
    # the binding limits change the control: the unconstrained row's figures differ
    free = rep.row("mpc-df")
    assert free.box_share is None
    assert abs(free.figures["force.peak"] - bind.figures["force.peak"]) > 1e-3 * free.figures["force.peak"]
    d = next(r for r in doc["rows"] if r["label"] == "mpc-df@box=binding")
    assert d["box_active_share"] >= 0.5 and d["input_hold"] == "zoh" and d["inner_loop_input_map_s"] is None


def test_inner_loop_row_times_the_plants_input_map(rows_report: tuple) -> None:
    rep, doc = rows_report
    r = rep.row("mpc-df@hold=inner_loop")
    assert r.input_hold == "inner_loop" and rep.row("mpc-df").input_hold == "zoh"
    exp = Experiment.from_model(str(SYSTEM), duration=0.1)
    assert r.inner_loop_evaluations == 4 * exp.options.substeps + 1
    assert r.inner_loop is not None and r.inner_loop.n == 110 and r.inner_loop.median > 0
    # the row's step time includes the replayed evaluations, step by step
    assert r.step.median >= r.inner_loop.median and r.step.n == 110
    d = next(x for x in doc["rows"] if x["label"] == "mpc-df@hold=inner_loop")
    assert d["inner_loop_input_map_s"]["n"] == 110 and d["inner_loop_evaluations_per_step"] == r.inner_loop_evaluations
    assert "inner us" in rep.table() and "inner_loop" in rep.table()


def test_a_row_that_does_not_bind_fails_its_check() -> None:
    spec = CaseSpec.parse("mpc-df@box=binding")
    c = SimpleNamespace(spec=spec, repeat_msgs=[], repeat_diffs=[0.0], figures={"a.peak": 1.0}, units={"a.peak": "m"},
                        fallbacks=0, diverged=False, box_share=0.3)
    chk = check_case(c, {spec.label: c}, (spec, "repeat_rtol"), BenchOptions(), {})
    assert not chk.passed and chk.failed == ("not binding",) and "30 %" in chk.messages[0]
    c.box_share = 0.6
    assert check_case(c, {spec.label: c}, (spec, "repeat_rtol"), BenchOptions(), {}).passed


def test_named_scenario_rows(tmp_path: Path) -> None:
    text = SYSTEM.read_text() + (
        "\n\ndef scenarios() -> dict:\n"
        "    \"\"\"The same regulation with a longer sample time.\"\"\"\n"
        "    from dataclasses import replace\n\n"
        "    return {\"slow\": replace(scenario(), Ts=0.02)}\n"
    )
    model = tmp_path / "bench_flat_named.py"
    model.write_text(text)
    rep = run_bench(["dfff", "dfff@scenario=slow"], model=str(model), steps=60, repeat=1, warmup=5)
    assert rep.passed
    slow, base = rep.row("dfff@scenario=slow"), rep.row("dfff")
    assert slow.scenario == "slow" and base.scenario == "default"  # the row states the scenario it ran
    assert slow.figures != base.figures and slow.step.n == base.step.n == 55  # 60 steps of its own Ts each
    with pytest.raises(UnknownOptionError, match="slow"):
        run_bench(["dfff@scenario=fast"], model=str(model), steps=60, repeat=1, warmup=5)


def test_recorded_box_qps_replayed_on_two_backends() -> None:
    exp = Experiment.from_model(str(SYSTEM), duration=0.8, input_hold="zoh")
    b = binding_bounds(exp, {"fast_mode": "buffer"}, 0.5)
    assert b["box_share"] >= 0.5 and b["v_max"][0] < 200.0  # tightened from the scenario's 200
    seq = record_qp_sequence(exp, {"fast_mode": "buffer", "v_min": b["v_min"], "v_max": b["v_max"]})
    assert len(seq) == 80 and seq.box_share >= 0.5 and seq.fallbacks == 0
    res = replay_qp_sequence(seq, ["daqp", "proxsuite", "no-such-backend"])
    for name in ("daqp", "proxsuite"):
        r = res[name]
        assert r.passed and r.times.size == 80 and np.all(r.times > 0), r.as_dict()
        assert r.max_dx <= 1e-5
    assert not res["no-such-backend"].passed and "no-such-backend" in res["no-such-backend"].error
    assert res["proxsuite"].cold_retries == 0 and res["daqp"].cold_retries is None
