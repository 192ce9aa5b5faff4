"""``flatmpc reproduce``: files, results.json vs report.md, claim rules, failure handling.

The end-to-end run uses a reduced duration (2 s, all twelve runs in a few seconds); the full 14 s
scenario is pinned by ``tests/test_reproduce_golden.py`` and run by CI's ``flatmpc reproduce``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flatmpc import paper
from flatmpc.cli import main
from flatmpc.errors import ConfigurationError
from flatmpc.reproduce import reproduce
from flatmpc.reproduce.figures import FIGURES
from flatmpc.reproduce.runs import DEFAULT_RUNS, RunSpec
from flatmpc.reproduce.tables import CLAIM_FACTOR, ROWS, _reproduced, fmt, fmt_pct
from flatmpc.simulation import SimulationResult

DURATION = 2.0


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int, str]:
    """``flatmpc reproduce --out tmp --duration 2`` once for the module: (out dir, exit code, stdout)."""
    out = tmp_path_factory.mktemp("reproduce")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["reproduce", "--out", str(out), "--duration", str(DURATION)])
    return out, code, buf.getvalue()


@pytest.fixture(scope="module")
def results(reproduced: tuple[Path, int, str]) -> dict[str, Any]:
    return json.loads((reproduced[0] / "results.json").read_text())


def test_exit_code_and_files(reproduced: tuple[Path, int, str]) -> None:
    out, code, stdout = reproduced
    assert code == 0, stdout
    for name, _ in FIGURES:
        png = out / name
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert (out / "report.md").is_file()
    assert (out / "results.json").is_file()
    for spec in DEFAULT_RUNS:
        if spec.main:
            for suffix in (".npz", ".csv"):
                assert (out / "runs" / f"{spec.id}{suffix}").is_file()


def test_progress_one_line_per_simulation(reproduced: tuple[Path, int, str]) -> None:
    stdout = reproduced[2]
    lines = [ln for ln in stdout.splitlines() if re.match(r"\[\s*\d+/\d+\]", ln)]
    assert len(lines) == len(DEFAULT_RUNS)
    n_steps = round(DURATION / paper.PAPER_SETTINGS["Ts"])
    for spec, line in zip(DEFAULT_RUNS, lines, strict=True):
        assert spec.label in line and " s " in line
        if spec.main:
            assert f"{n_steps} steps" in line and line.rstrip().endswith("ok")
    assert "Table 2: peak values" in stdout and "Table 3: RMS values" in stdout and "Headline claims" in stdout


def test_results_json_holds_every_table_number(results: dict[str, Any], reproduced: tuple[Path, int, str]) -> None:
    assert results["complete"] is True
    assert results["settings"]["duration"] == DURATION
    assert results["settings"]["same_as_paper"]["duration"] is False  # the reduced run says so
    runs = results["runs"]
    for stat, published in (("peak", paper.PEAK), ("rms", paper.RMS)):
        rows = results["tables"][stat]["rows"]
        assert [(r["paper_quantity"], r["ours_quantity"]) for r in rows] == [
            (s.paper_quantity, s.ours_quantity) for s in ROWS]
        for r in rows:
            for ctrl in ("mpc-df", "dfff"):
                cell = r[ctrl]
                # ours is the run's metric, the paper's is flatmpc.paper's, the deviation follows from both
                assert cell["ours"] == runs[ctrl]["metrics"]["quantities"][r["ours_quantity"]][stat]
                assert cell["paper"] == published[ctrl][r["paper_quantity"]]
                assert cell["deviation_pct"] == pytest.approx(100.0 * (cell["ours"] / cell["paper"] - 1.0), rel=1e-12)
    # the metrics in results.json are those of the saved logs
    log = SimulationResult.load(reproduced[0] / "runs" / "mpc-df.npz")
    zs = np.abs(log.quantity("chassis_displacement"))
    assert runs["mpc-df"]["metrics"]["quantities"]["chassis_displacement"]["peak"] == float(np.max(zs))
    assert len(results["claims"]) == 2 * (len(paper.CLAIMS) + 1)  # acceleration: chassis and wheel rows


def _md_rows(text: str, heading: str) -> list[list[str]]:
    """The body rows of the first markdown table after ``heading``."""
    part = text.split(heading, 1)[1]
    rows = []
    started = False
    for line in part.splitlines():
        if line.startswith("|"):
            started = True
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= set("-:") for c in cells):
                rows.append(cells)
        elif started:
            break
    return rows[1:]  # drop the header


def test_report_numbers_are_results_numbers(results: dict[str, Any], reproduced: tuple[Path, int, str]) -> None:
    report = (reproduced[0] / "report.md").read_text()
    for stat, heading in (("peak", "## Table 2"), ("rms", "## Table 3")):
        md = _md_rows(report, heading)
        rows = results["tables"][stat]["rows"]
        assert len(md) == len(rows)
        for cells, r in zip(md, rows, strict=True):
            assert cells[0] == r["label"]
            expect = []
            for ctrl in ("mpc-df", "dfff"):
                expect += [fmt(r[ctrl]["ours"]), fmt(r[ctrl]["paper"]), fmt_pct(r[ctrl]["deviation_pct"])]
            assert cells[2:] == expect
    claims = _md_rows(report, "## Headline claims")
    assert len(claims) == len(results["claims"])
    for cells, c in zip(claims, results["claims"], strict=True):
        assert cells[5] == fmt_pct(c["ours_pct"])
        assert ("not reproduced" in cells[7]) == (not c["reproduced"])
    timing = _md_rows(report, "## MPC-DF solve time per step")[0]
    tm = results["findings"]["timing"]
    assert timing[1:5] == [fmt(tm["median_ms"]), fmt(tm["p99_ms"]), fmt(tm["max_ms"]), fmt(tm["mean_ms"])]
    assert timing[5] == fmt(1e3 * paper.PAPER_AVG_OPT_TIME_S)
    assert results["machine"]["cpu_model"] in report

    # every number of the findings appears in the report, formatted as results.json holds it
    def leaves(obj: Any, path: str = "") -> list[tuple[str, float]]:
        if isinstance(obj, dict):
            return [x for k, v in obj.items() for x in leaves(v, f"{path}/{k}")]
        if isinstance(obj, (int, float)) and not isinstance(obj, bool):
            return [(path, float(obj))]
        return []

    missing = [(p, v) for p, v in leaves(results["findings"]) if fmt(v) not in report]
    assert not missing, missing


def test_report_sections_and_figure_links(reproduced: tuple[Path, int, str]) -> None:
    report = (reproduced[0] / "report.md").read_text()
    for heading in ("## Settings", "## Table 2", "## Table 3", "## Headline claims", "## Figures",
                    "## MPC-DF solve time per step", "## Where we differ from the paper, and why"):
        assert heading in report
    for name, _ in FIGURES:
        assert f"]({name})" in report
    assert "differs from the paper's settings in: duration" in report


def test_claim_rule() -> None:
    # reductions: same sign and within the factor
    assert _reproduced(-60.0, -60.0) and _reproduced(-60.0, -30.0) and _reproduced(-60.0, -100.0)
    assert not _reproduced(-60.0, -29.0) and not _reproduced(-60.0, 0.0) and not _reproduced(-60.0, 10.0)
    assert not _reproduced(-7.0, -14.5) and _reproduced(-7.0, -3.5)
    assert CLAIM_FACTOR == 2.0
    # bounds: at most the claimed increase
    assert _reproduced(1.0, 0.99) and _reproduced(1.0, -5.0) and not _reproduced(1.0, 1.01)


def test_bad_duration_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="whole number of sample times"):
        reproduce(tmp_path, duration=0.0123)
    assert main(["reproduce", "--out", str(tmp_path), "--duration", "0.0123"]) == 1


def test_runs_must_include_the_main_runs(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="main run"):
        reproduce(tmp_path, runs=[s for s in DEFAULT_RUNS if s.id != "dfff"], duration=0.05)


def test_failing_main_run_exits_1(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    # DF-FF with right-half-plane poles diverges: a main run fails -> exit 1, logs and results.json kept
    unstable = RunSpec("dfff", "dfff", "DF-FF (unstable poles)", "main", overrides={"poles": [40.0] * 4})
    specs = (DEFAULT_RUNS[0], unstable)
    import flatmpc.reproduce.runs as run_module

    monkeypatch.setattr(run_module, "DEFAULT_RUNS", specs)
    code = main(["reproduce", "--out", str(tmp_path), "--duration", "1.0"])
    err = capsys.readouterr().err
    assert code == 1
    assert "main simulation DF-FF (unstable poles) ('dfff') failed: DivergenceError" in err
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["complete"] is False and "dfff" in res["failed_main"]
    assert res["runs"]["dfff"]["completed"] is False and res["runs"]["dfff"]["failed_at_s"] > 0
    assert res["runs"]["mpc-df"]["completed"] is True
    assert not (tmp_path / "report.md").exists()
    assert (tmp_path / "runs" / "dfff.npz").is_file()  # the log up to the divergence


def test_failing_reference_run_is_a_finding(tmp_path: Path) -> None:
    # a non-main run that diverges is recorded, the reproduction still completes
    specs = (*DEFAULT_RUNS[:2], RunSpec("dfff_bad", "dfff", "DF-FF (unstable)", "diagnostic",
                                        overrides={"poles": [40.0] * 4}))
    res = reproduce(tmp_path, duration=1.0, runs=specs)
    assert res.ok
    bad = res.record("dfff_bad")
    assert not bad.ok and bad.error is not None and bad.error.startswith("DivergenceError")
    report = (tmp_path / "report.md").read_text()
    assert "`dfff_bad` (diagnostic) did not complete" in report


def test_zoh_diagnostics_run_the_papers_prediction_and_the_u_held_one(reproduced: tuple[Path, int, str]) -> None:
    """The zero-order-hold diagnostics keep the paper's v-held prediction (the factories would choose u under the
    zoh); the u-held one is its own run, and the report says how it compares."""
    runs = {r.id: r for r in DEFAULT_RUNS}
    assert dict(runs["mpc-df_zoh"].overrides)["prediction_hold"] == "v"
    assert dict(runs["mpc-df-preview_zoh"].overrides)["prediction_hold"] == "v"
    assert dict(runs["mpc-df_zoh_u"].overrides)["prediction_hold"] == "u" and runs["mpc-df_zoh_u"].input_hold == "zoh"
    out, _, _ = reproduced
    text = (out / "report.md").read_text()
    assert "prediction_hold='u'" in text and "`mpc-df_zoh_u`" in text
