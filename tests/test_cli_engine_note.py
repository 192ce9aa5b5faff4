"""simulate and compare say where MPC-DF's step runs: "step in C" / "step in Python" in simulate's header, and a
``note:`` with the reason when ``engine="auto"`` could not take the C step (a user would otherwise see only a
slower step time)."""

from __future__ import annotations

from pathlib import Path

import pytest

from flatmpc.cli import main

pytestmark = pytest.mark.compiled  # the C step itself

STROKE = str(Path(__file__).with_name("natural_models") / "stroke_actuator.py")
RADIANT = str(Path(__file__).with_name("natural_models") / "radiant_block.py")


def test_simulate_names_the_c_step(capfd: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--model", STROKE, "--controller", "mpc-df", "--duration", "0.05"]) == 0
    out, err = capfd.readouterr()
    (line,) = [ln for ln in out.splitlines() if ln.startswith("stroke_actuator: ")]
    assert "step in C" in line, line
    assert "runs its step in Python" not in out + err


def test_simulate_and_compare_say_why_the_step_is_python(capfd: pytest.CaptureFixture[str]) -> None:
    # input limits on the radiant block's scenario, whose prediction the C step with rows does not run
    # (its disturbance model): the note names the cause
    assert main(["simulate", "--model", RADIANT, "--controller", "mpc-df", "--duration", "5"]) == 0
    out, err = capfd.readouterr()
    (line,) = [ln for ln in out.splitlines() if ln.startswith("radiant_block: ")]
    assert "step in Python" in line, line
    notes = [ln for ln in (out + err).splitlines() if ln.startswith("note: mpc-df runs its step in Python")]
    rows = "the C step with QP rows (input limits, state constraints): "
    assert len(notes) == 1 and rows in notes[0] and "engine=" in notes[0], out + err
    assert main(["compare", "--model", RADIANT, "--controllers", "mpc-df,dfff", "--duration", "5", "--no-plots"]) == 0
    out, err = capfd.readouterr()
    notes = [ln for ln in (out + err).splitlines() if ln.startswith("note: mpc-df runs its step in Python")]
    assert len(notes) == 1 and rows in notes[0], out + err
