"""A long closed loop reports its progress (simulate's ``progress``, the CLI's lines); a short one says nothing."""

import contextlib
import io

import numpy as np
import pytest

import flatmpc.simulation.progress as loop_progress
from flatmpc.cli import main
from flatmpc.experiment import Experiment
from flatmpc.simulation.progress import LoopProgress


def test_a_short_run_reports_nothing():
    exp = Experiment.from_model("quarter_car", road="paper", duration=0.1)
    seen: list[LoopProgress] = []
    exp.run("dfff", progress=seen.append)
    assert seen == []


def test_reports_step_time_and_slowest(monkeypatch):
    monkeypatch.setattr(loop_progress, "FIRST_REPORT", 0.0)
    monkeypatch.setattr(loop_progress, "REPORT_EVERY", 0.0)
    exp = Experiment.from_model("quarter_car", road="paper", duration=0.1)
    seen: list[LoopProgress] = []
    res = exp.run("dfff", progress=seen.append)
    N = res.n_steps
    assert [r.step for r in seen] == list(range(1, N))  # before every step but the first
    assert all(r.steps == N and r.Ts == pytest.approx(exp.scenario.Ts) for r in seen)
    times = np.asarray(res.step_time, dtype=float)
    for r in seen:
        assert r.slowest == pytest.approx(times[: r.step].max(), rel=1e-9)
        assert r.slowest_step == int(np.argmax(times[: r.step]))
    elapsed = [r.elapsed for r in seen]
    assert elapsed == sorted(elapsed) and elapsed[0] > 0.0
    last = seen[-1]
    assert last.remaining == pytest.approx(last.elapsed / last.step)
    assert last.line("dfff").startswith(f"dfff: step {N - 1} of {N} (t = ")


def test_cli_simulate_prints_progress_on_stderr(monkeypatch):
    monkeypatch.setattr(loop_progress, "FIRST_REPORT", 0.0)
    monkeypatch.setattr(loop_progress, "REPORT_EVERY", 1e9)  # one report, before step 1
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["simulate", "--controller", "dfff", "--road", "paper", "--duration", "0.1"])
    assert code == 0
    lines = [ln for ln in err.getvalue().splitlines() if "so far" in ln]
    assert len(lines) == 1 and lines[0].startswith("  dfff: step 1 of 20 (t = 0.005 s)")
    assert "so far" not in out.getvalue()  # the report on stdout stays the report


def test_compare_prints_progress(monkeypatch):
    monkeypatch.setattr(loop_progress, "FIRST_REPORT", 0.0)
    monkeypatch.setattr(loop_progress, "REPORT_EVERY", 1e9)
    from flatmpc.compare import compare

    lines: list[str] = []
    compare("quarter_car", ["dfff", "passive"], "paper", duration=0.1, progress=lines.append)
    running = [ln for ln in lines if "so far" in ln]
    assert [ln.split(":")[0] for ln in running] == ["  [1/2] dfff", "  [2/2] passive"]
