"""``--sensor-rate`` that is not the control rate divided by a whole number is a usage error naming the flag.

It was refused only inside the estimator, after the maps were derived, as ``SensorSet.rate = ...`` with exit 1.
"""

import pytest

from flatmpc.cli import main


@pytest.mark.parametrize("command", ["simulate", "compare"])
def test_bad_rate_exits_2_with_the_flag_and_valid_rates(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    which = ["--controller", "dfff"] if command == "simulate" else ["--controllers", "dfff"]
    rc = main([command, "--model", "quarter_car", *which, "--estimator", "ekf", "--sensor-rate", "300",
               "--duration", "0.1"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "--sensor-rate 300 Hz: expected the control rate 200 Hz" in err and "--sensor-rate 200." in err


def test_ts_given_on_the_command_line_is_the_one_checked(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["simulate", "--model", "quarter_car", "--controller", "dfff", "--estimator", "ekf",
               "--sensor-rate", "75", "--ts", "0.01", "--duration", "0.1"])
    err = capsys.readouterr().err
    assert rc == 2 and "control rate 100 Hz (Ts = 0.01 s)" in err and "--sensor-rate 50" in err
