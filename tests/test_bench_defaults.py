"""``flatmpc bench`` with its defaults: the quick set, no project targets, rows that cannot apply
skipped with the reason, a row budget, and the finished rows kept on Ctrl-C."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from flatmpc.bench import CaseSpec, expand_specs, quick_specs, run_bench
from flatmpc.cli import main
from flatmpc.controllers.dfff import DFFFController

SHORT = ["--steps", "60", "--repeat", "1", "--warmup", "5"]
QUICK = ["mpc-df", "mpc-df@fast_mode=buffer", "mpc-df@solver=daqp@unconstrained_fast_path=false", "nmpc-ipopt",
         "dfff", "passive"]


def test_quick_is_the_default_set_and_has_no_long_rows() -> None:
    labels = [s.label for s in quick_specs()[0]]
    assert labels == QUICK
    assert [s.label for s in expand_specs("quick")[0]] == QUICK
    assert not any("box=" in lab or "qpsolvers" in lab or "hold=" in lab for lab in labels)
    assert len(expand_specs("suite")[0]) > len(labels)  # the project's full suite stays available by name


def test_cli_bench_reports_no_project_targets(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "out.json"
    assert main(["bench", "--controllers", "dfff,passive", *SHORT, "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "MISS" not in out and "targets" not in out
    assert json.loads(path.read_text())["targets"] == []
    assert "[2/2] passive done" in out and "s left" in out  # progress with the time left


def _slow_dfff(monkeypatch: pytest.MonkeyPatch, seconds: float) -> None:
    step = DFFFController.step

    def slow(self, t, x, dbar, preview):  # type: ignore[no-untyped-def]
        time.sleep(seconds)
        return step(self, t, x, dbar, preview)

    monkeypatch.setattr(DFFFController, "step", slow)


def test_row_over_its_budget_is_skipped_with_its_step_time(monkeypatch: pytest.MonkeyPatch) -> None:
    _slow_dfff(monkeypatch, 0.02)
    t0 = time.perf_counter()
    rep = run_bench(["passive", "dfff"], steps=60, repeat=1, warmup=5, row_budget=0.2)
    assert time.perf_counter() - t0 < 30.0  # the 60 steps of 20 ms would take 1.2 s per run, 2.4 s in all
    assert [r.label for r in rep.rows] == ["passive"] and rep.passed
    why = dict(rep.skipped)["dfff"]
    assert "0.2 s row budget" in why and "ms per step" in why


def test_timed_runs_stay_within_the_row_budget(monkeypatch: pytest.MonkeyPatch) -> None:
    _slow_dfff(monkeypatch, 0.004)  # 60 steps: about 0.25 s per run
    lines: list[str] = []
    rep = run_bench(["dfff"], steps=60, repeat=5, warmup=5, row_budget=0.8, progress=lines.append)
    row = rep.row("dfff")
    assert 1 <= len(row.repeat_medians) < 5 and rep.passed
    assert any("timed run(s), the row budget of 0.8 s" in line for line in lines), lines


def test_interrupt_keeps_the_finished_rows(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    def interrupted(self, t, x, dbar, preview):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    monkeypatch.setattr(DFFFController, "step", interrupted)
    rep = run_bench(["passive", "dfff", "passive@scenario=default"], steps=60, repeat=1, warmup=5)
    assert rep.interrupted and [r.label for r in rep.rows] == ["passive"]
    assert {lab for lab, _ in rep.skipped} == {"dfff", "passive@scenario=default"}
    path = tmp_path / "partial.json"
    assert main(["bench", "--controllers", "passive,dfff", *SHORT, "--json", str(path)]) == 130
    out = capsys.readouterr().out
    doc = json.loads(path.read_text())
    assert doc["interrupted"] is True and [r["label"] for r in doc["rows"]] == ["passive"]
    assert "interrupted (Ctrl-C): 1 configuration(s) finished" in out


def test_set_row_that_cannot_bind_is_skipped_a_named_one_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    import flatmpc.bench.qp_cases as qp_cases
    import flatmpc.bench.specs as specs

    def weak(exp, overrides=None, share=0.5, **kw):  # type: ignore[no-untyped-def]
        return {"v_min": (-1e9,), "v_max": (1e9,), "box_share": 0.2}  # never binds

    monkeypatch.setattr(qp_cases, "binding_bounds", weak)
    monkeypatch.setattr(specs, "quick_specs", lambda: ([CaseSpec.parse("mpc-df@box=binding"),
                                                        CaseSpec.parse("mpc-df@box=binding@solver=daqp"),
                                                        CaseSpec("passive")], []))
    rep = run_bench("quick", steps=60, repeat=1, warmup=5)
    assert [r.label for r in rep.rows] == ["passive"] and rep.passed
    why = dict(rep.skipped)
    assert set(why) == {"mpc-df@box=binding", "mpc-df@box=binding@solver=daqp"}
    assert "at most 20 %" in why["mpc-df@box=binding"] and "50 %" in why["mpc-df@box=binding"]
    named = run_bench(["mpc-df@box=binding"], steps=60, repeat=1, warmup=5)  # asked for by name: run, and fails
    assert not named.passed and "not binding" in named.rows[0].check.failed


@pytest.mark.slow
def test_cli_bench_with_defaults_passes_on_the_quarter_car(capsys: pytest.CaptureFixture[str]) -> None:
    t0 = time.perf_counter()
    assert main(["bench"]) == 0
    out = capsys.readouterr().out
    assert f"correctness: {len(QUICK)}/{len(QUICK)} passed" in out and "MISS" not in out
    assert time.perf_counter() - t0 < 300.0  # about a minute on an idle 2-core machine


def test_set_rows_that_cannot_run_on_a_model_are_skipped_named_ones_are_not(monkeypatch: pytest.MonkeyPatch) -> None:
    import flatmpc.bench.specs as specs
    from flatmpc.errors import ConfigurationError

    monkeypatch.setattr(specs, "quick_specs", lambda: ([CaseSpec("passive"), CaseSpec("dfff")], []))
    rep = run_bench("quick", model="two_tank", steps=60, repeat=1, warmup=5)  # the tanks drain without control
    assert [r.label for r in rep.rows] == ["dfff"] and rep.passed
    assert "closed loop diverged" in dict(rep.skipped)["passive"]
    named = run_bench(["passive"], model="two_tank", steps=60, repeat=1, warmup=5)
    assert not named.passed and "diverged" in named.rows[0].check.failed
    # a backend that falls back on most steps has no solve to time
    from flatmpc.controllers.base import StepStatus

    real_step = DFFFController.step

    def failing(self, t, x, dbar, preview):  # type: ignore[no-untyped-def]
        u = real_step(self, t, x, dbar, preview)
        self.last_status = StepStatus.FALLBACK
        return u

    monkeypatch.setattr(DFFFController, "step", failing)
    monkeypatch.setattr(specs, "quick_specs", lambda: ([CaseSpec("passive"), CaseSpec("dfff")], []))
    rep = run_bench("quick", steps=60, repeat=1, warmup=5)
    assert [r.label for r in rep.rows] == ["passive"] and "fell back on 60 of 60 steps" in dict(rep.skipped)["dfff"]
    monkeypatch.setattr(DFFFController, "step", real_step)
    # a configuration the model cannot build (as MPC-DF refuses quantity weights on a nonlinear state map)
    import flatmpc.controllers.mpc_df as mpc_df

    def refuse(*a, **k):  # type: ignore[no-untyped-def]
        raise ConfigurationError("MPCDFOptions.quantities: quantity weights need a linear state map.")

    monkeypatch.setattr(mpc_df, "make_mpc_df", refuse)
    monkeypatch.setattr(specs, "quick_specs", lambda: ([CaseSpec("mpc-df"), CaseSpec.parse("mpc-df@fast_mode=buffer"),
                                                        CaseSpec("passive")], []))
    rep = run_bench("quick", steps=40, repeat=1, warmup=5)
    assert [r.label for r in rep.rows] == ["passive"]
    why = dict(rep.skipped)
    assert why["mpc-df"].startswith("cannot be built here: MPCDFOptions.quantities")
    assert "mpc-df@fast_mode=buffer" in why
    with pytest.raises(ConfigurationError):
        run_bench(["mpc-df"], steps=40, repeat=1, warmup=5)


@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_ipopt_with_fewer_timed_runs_than_the_row_keeps_the_speed_ratio(monkeypatch: pytest.MonkeyPatch) -> None:
    from flatmpc.controllers.nmpc import NMPCController

    step = NMPCController.step

    def slow(self, t, x, dbar, preview):  # type: ignore[no-untyped-def]
        time.sleep(0.05)
        return step(self, t, x, dbar, preview)

    monkeypatch.setattr(NMPCController, "step", slow)  # 20 steps: 1.0 s of sleep + IPOPT's ~0.5 s per run
    rep = run_bench(["dfff", "nmpc-ipopt"], steps=20, repeat=3, warmup=5, row_budget=3.5)  # 1 or 2 timed runs
    ipopt, dfff = rep.row("nmpc-ipopt"), rep.row("dfff")
    assert len(ipopt.repeat_medians) < len(dfff.repeat_medians) == 3
    lo, hi = dfff.speedup_range
    assert 0 < lo <= hi and dfff.speedup_vs_ipopt > 0
