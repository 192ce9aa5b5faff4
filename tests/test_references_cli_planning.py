"""CLI: ``flatmpc plan`` with limits on quantities, end points in motion, --optimal and --min-time, and its
one-line errors (exit 2) for a motion too fast to reach or a --limit the plan leaves."""

from __future__ import annotations

import pytest

from flatmpc.cli import main


def _run(argv, capsys):
    try:
        code = main(["plan", "two_tank", *argv])
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_too_fast_a_motion_is_one_line_with_the_shortest_T(capsys):
    code, out, err = _run(["--from", "h2=10", "--to", "h2=15", "--T", "0.001"], capsys)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("flatmpc plan: error: the plan over T = 0.001 s is too fast")
    assert "shortest polynomial plan within every limit and range takes T = 9" in err and "Traceback" not in err


def test_a_limit_on_a_quantity_is_checked(capsys):
    code, out, err = _run(["--from", "h2=10", "--to", "h2=15", "--T", "60", "--limit", "pump_flow=0:20"], capsys)
    assert "quantity pump_flow leaves [0, 20] cm^3/s" in out and "limits [0, 20]" in out
    assert code == 2 and err.count("\n") == 1 and "leaves --limit pump_flow=0:20" in err and "--optimal" in err
    # a slow enough motion stays inside it
    code, out, _ = _run(["--from", "h2=10", "--to", "h2=11", "--T", "300", "--limit", "pump_flow=0:20"], capsys)
    assert code == 0 and "stays inside every state's, input's and quantity's limits" in out


def test_end_in_motion_needs_after(capsys):
    argv = ["--from", "h_upper=10", "--from", "h_lower=10", "--to", "h2=12", "--to", "h2_d1=0.01", "--T", "150"]
    code, _, err = _run(argv, capsys)
    assert code == 2 and "end point is not at rest: h2_d1 = 0.01" in err and "after='continue'" in err
    code, out, _ = _run([*argv, "--after", "continue"], capsys)
    assert code == 0 and "after='continue'" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--from", "h2=10", "--to", "h2=15", "--min-time", "--T", "60"], "--min-time finds T itself"),
        (["--from", "h2=10", "--to", "h2=15"], "give the duration --T"),
        (["--from", "h2=10", "--to", "h2=15", "--T", "60", "--after", "stay"], "argument --after"),
        (["--from", "h2=10", "--to", "h2=15", "--T", "60", "--end-input", "u=3"], "inputs go with a state"),
    ],
)
def test_bad_planning_flags_exit_2(argv, message, capsys):
    code, _, err = _run(argv, capsys)
    assert code == 2 and message in err


@pytest.mark.slow
def test_optimal_and_minimum_time_from_the_command_line(capsys, tmp_path):
    code, out, _ = _run(["--from", "h2=10", "--to", "h2=15", "--min-time", "--out", str(tmp_path)], capsys)
    assert code == 0 and "minimum-time plan: T = " in out and "binding limits: " in out
    assert "stays inside every" in out and (tmp_path / "two_tank_plan.csv").is_file()
    code, out, _ = _run(["--from", "h2=10", "--to", "h2=15", "--T", "150", "--optimal", "--limit", "pump_flow=0:20"],
                        capsys)
    assert code == 0 and "optimal plan over T = 150 s" in out and "quantity pump_flow at its upper limit 20" in out
    code, _, err = _run(["--from", "h2=10", "--to", "h2=15", "--T", "60", "--optimal", "--cost", "effort"], capsys)
    assert code == 2 and err.count("\n") == 1 and "shortest feasible duration is T = " in err
