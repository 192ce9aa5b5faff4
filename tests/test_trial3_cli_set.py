"""``--set`` on simulate (``KEY=VALUE``) and compare (``CONTROLLER.KEY=VALUE``): the controller options the notes
and the divergence advice name (disturbance_model, prediction_hold, hold_update_tol, engine, ...) can be given on
the command line, as export's ``--set`` and bench's ``NAME@KEY=VALUE`` already could."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from flatmpc.cli import main
from flatmpc.cli._args import assignment, controller_assignment

RADIANT = str(Path(__file__).with_name("natural_models") / "radiant_block.py")


def test_assignments_parse() -> None:
    assert assignment("prediction_hold=v") == ("prediction_hold", "v")
    assert assignment("hold_update_tol=None") == ("hold_update_tol", None)
    assert controller_assignment("mpc-df.Np=30") == ("mpc-df", "Np", 30)
    assert controller_assignment("nmpc-ipopt.solver=qpsolvers:osqp") == ("nmpc-ipopt", "solver", "qpsolvers:osqp")
    for bad in ("Np=30", ".Np=30", "mpc-df.=3", "mpc-df.Np"):
        with pytest.raises(argparse.ArgumentTypeError):
            controller_assignment(bad)


@pytest.mark.compiled
def test_simulate_set_takes_the_option(capfd: pytest.CaptureFixture[str]) -> None:
    # the radiant block's limits run MPC-DF's step in Python under the paper's disturbance model (the note says
    # why); --set disturbance_model=preview is the configuration the C step with rows runs
    argv = ["simulate", "--model", RADIANT, "--controller", "mpc-df", "--duration", "5"]
    assert main(argv) == 0
    out, _ = capfd.readouterr()
    assert "step in Python" in out
    assert main([*argv, "--set", "disturbance_model=preview"]) == 0
    out, err = capfd.readouterr()
    (line,) = [ln for ln in out.splitlines() if ln.startswith("radiant_block: ")]
    assert "step in C" in line and "runs its step in Python" not in out + err, out + err
    assert main([*argv, "--set", "no_such_option=1"]) == 2
    _, err = capfd.readouterr()
    assert "unknown mpc-df option 'no_such_option'" in err, err


def test_compare_set_reaches_only_its_controller(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    base = ["compare", "--model", RADIANT, "--controllers", "dfff,lqr", "--duration", "20", "--no-plots"]

    def costs(*extra: str) -> dict[str, float]:
        out_dir = tmp_path / str(len(list(tmp_path.iterdir())))
        assert main([*base, "--out", str(out_dir), *extra]) == 0
        capfd.readouterr()
        (js,) = out_dir.glob("*.json")
        data = json.loads(js.read_text())
        return {r["controller"]: r["closed_loop_cost"] for r in data["controllers"]}

    plain, fast = costs(), costs("--set", "dfff.bandwidth=2.0")
    assert fast["dfff"] != pytest.approx(plain["dfff"], rel=1e-6) and fast["lqr"] == plain["lqr"], (plain, fast)
    assert main([*base, "--set", "mpc-df.Np=3"]) == 2  # a controller that is not compared
    _, err = capfd.readouterr()
    assert "Override only compared controllers" in err, err
