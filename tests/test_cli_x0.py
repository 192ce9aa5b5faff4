"""``--x0 NAME=VALUE`` (simulate, compare) and ``Experiment.from_model(x0=...)``: start elsewhere without a copy
of the model file (a new user's trial wrote one per start angle)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.cli import main
from flatmpc.errors import UnknownOptionError
from flatmpc.experiment import Experiment

LEVER = str(Path(__file__).parent / "natural_models" / "lever_link.py")


def test_the_given_states_replace_the_scenarios_and_the_others_stay() -> None:
    base = Experiment.from_model(LEVER)
    moved = Experiment.from_model(LEVER, x0={"w": 0.5})
    assert moved.x0[1] == 0.5 and moved.x0[0] == base.x0[0]  # theta stays the scenario's
    flat = Experiment.from_model("half_car", x0={"zc": 0.01})  # a scenario that starts at the flat origin
    assert flat.scenario.initial_state == "given" and flat.x0[0] == 0.01 and np.all(flat.x0[1:] == 0.0)
    with pytest.raises(UnknownOptionError, match="unknown state 'nope'"):
        Experiment.from_model(LEVER, x0={"nope": 1.0})


def test_simulate_and_compare_start_at_x0(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["simulate", "--model", LEVER, "--controller", "dfff", "--x0", "theta=1.2", "--x0", "w=0.1",
                 "--duration", "0.1", "--out", str(out)]) == 0
    data = np.load(next(out.glob("*.npz")))
    np.testing.assert_allclose(data["x"][0], [1.2, 0.1])
    assert main(["compare", "--model", LEVER, "--controllers", "dfff", "--x0", "theta=1.0", "--duration", "0.1",
                 "--no-plots"]) == 0
    capfd.readouterr()
    for bad in (["--x0", "theta=abc"], ["--x0", "theta=1", "--x0", "theta=2"], ["--x0", "nope=1"]):
        try:  # argparse's usage errors leave through SystemExit, the model's through the exit code
            rc = main(["simulate", "--model", LEVER, "--controller", "dfff", "--duration", "0.1", *bad])
        except SystemExit as exc:
            rc = exc.code
        err = capfd.readouterr().err
        assert rc == 2 and ("--x0" in err or "unknown state 'nope'" in err), (bad, rc, err)


def test_a_start_beyond_the_operating_region_is_refused_before_any_work(capfd: pytest.CaptureFixture[str]) -> None:
    """A given state beyond its range by more than the range's width would fail the region rule at once; a start
    outside the range but within that margin (a coil switched on below the box) is allowed."""
    from flatmpc.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match=r"x0: zs = 2 m lies beyond its range \[-0.15, 0.15\] m"):
        Experiment.from_model("quarter_car", x0={"zs": 2.0})
    assert Experiment.from_model("quarter_car", x0={"zs": 0.2}).x0[0] == 0.2
    capfd.readouterr()  # (that start's note: outside the verified box)
    assert main(["export", "quarter_car", "--out", "/nonexistent_never", "--x0", "zs=2"]) == 1
    err = capfd.readouterr().err
    assert "x0: zs = 2 m lies beyond its range" in err and len(err.strip().splitlines()) == 1, err


def test_a_start_outside_the_verified_box_is_noted() -> None:
    """Inside the operating region but outside a state's range (the box the maps are verified on): a note, no error."""
    from flatmpc.notes import forget, notes_said

    forget()
    exp = Experiment.from_model("quarter_car", x0={"zs": 0.2})  # range [-0.15, 0.15] m
    assert exp.x0[0] == 0.2
    said = [t for t in notes_said() if t.startswith("x0: zs = 0.2 m outside [-0.15, 0.15] m")]
    assert len(said) == 1, notes_said()
    forget()
    Experiment.from_model("quarter_car", x0={"zs": 0.1})
    assert not [t for t in notes_said() if t.startswith("x0:")]
