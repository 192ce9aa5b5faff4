"""flatmpc bench says the runs' warnings as flatmpc compare does (one line per message): here maps that failed
their verification (our diode heater, whose box holds the input's singular point V = 0)."""

from __future__ import annotations

from pathlib import Path

from flatmpc.bench import BenchOptions, run_bench
from flatmpc.cli._warnings import warning_lines

DIODE = str(Path(__file__).with_name("natural_models") / "diode_plate.py")


def test_the_bench_report_carries_the_runs_warnings(capsys) -> None:
    from flatmpc.cli import main

    report = run_bench("mpc-df", BenchOptions(model=DIODE, repeat=1, steps=10))
    assert any(lab == "mpc-df" and "failed their verification" in msg for lab, msg in report.warnings)
    main(["bench", "--model", DIODE, "--controllers", "mpc-df", "--repeat", "1", "--steps", "10"])
    err = capsys.readouterr().err
    assert err.count("failed their verification") == 1 and "warning: mpc-df runs on flatness maps" in err


def test_warning_lines_say_a_message_once_for_every_run() -> None:
    lines = warning_lines([("a", "a runs on x"), ("b", "b runs on x"), ("a", "the road ends"), ("b", "the road ends")])
    assert lines == ["warning: a, b: each runs on x", "warning: the road ends"]
