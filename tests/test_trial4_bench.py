"""flatmpc bench: the speed-up against the NMPC-IPOPT row of the same configuration, J, the fallback share.

On tests/natural_models/series_field_motor.py (series-wound motor, speed steps; cold_start at the
input map's singular point, where NMPC-IPOPT with its default decision v falls back on every step).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from flatmpc.bench import run_bench
from flatmpc.bench.checks import FALLBACK_FAIL_SHARE
from flatmpc.compare import compare

MOTOR = str(Path(__file__).with_name("natural_models") / "series_field_motor.py")
STEPS = 30


@pytest.fixture(scope="module")
def report():
    return run_bench(["mpc-df@Np=10", "mpc-df@Np=12", "nmpc-ipopt@Np=10"], model=MOTOR, steps=STEPS, repeat=1)


def test_speedup_against_the_ipopt_row_of_the_same_horizon(report) -> None:
    assert report.row("mpc-df@Np=10").speedup_vs_ipopt is not None  # the override form of the same Np
    assert report.row("nmpc-ipopt@Np=10").speedup_vs_ipopt == pytest.approx(1.0)
    assert report.row("mpc-df@Np=12").speedup_vs_ipopt is None  # no IPOPT row at Np = 12: '-', not Np = 10's
    lines = report.table().splitlines()
    row = next(ln for ln in lines if ln.startswith("mpc-df@Np=12 "))
    assert " - " in row


def test_bench_j_is_the_j_compare_prints(report) -> None:
    res = compare(MOTOR, ["mpc-df", "nmpc-ipopt"], duration=STEPS * 0.01,
                  overrides={"mpc-df": {"Np": 12}, "nmpc-ipopt": {"Np": 10}})
    by_name = {r.name: r.cost for r in res.runs}
    assert report.row("mpc-df@Np=12").cost == pytest.approx(by_name["mpc-df"], rel=1e-12)
    assert report.row("nmpc-ipopt@Np=10").cost == pytest.approx(by_name["nmpc-ipopt"], rel=1e-12)
    assert report.as_dict()["rows"][0]["closed_loop_cost"] == report.rows[0].cost
    head = next(ln for ln in report.table().splitlines() if ln.startswith("configuration"))
    assert " J " in head


def test_a_row_that_falls_back_on_most_steps_fails_its_check() -> None:
    rep = run_bench(["nmpc-ipopt@decision=v"], model=MOTOR, scenario="cold_start", steps=10, repeat=1)
    row = rep.row("nmpc-ipopt@decision=v")
    assert row.status_counts["FALLBACK"] > FALLBACK_FAIL_SHARE * 10  # decision v at i = 0: every step
    assert not row.check.passed and "fallback share" in row.check.failed
    assert not rep.passed
    assert any("more than 50 %" in m for m in row.check.messages)
