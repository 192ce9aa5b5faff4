"""A named road on a two-axle model runs under both axles with the scenario's wheelbase; a road whose channels do not
fit the system, named on the command line, is a usage error (exit 2), as are sensors without an estimator."""

from flatmpc.cli import main
from flatmpc.experiment import Experiment
from flatmpc.roads import AxleRoad


def test_a_named_road_takes_the_scenarios_axles():
    exp = Experiment.from_model("half_car", road="iso8608:C")
    d = exp.disturbance
    assert isinstance(d, AxleRoad) and d.nd == 2 and d.name == "iso8608-C-axles"
    assert d.wheelbase == exp.scenario.road.wheelbase


def test_mismatched_road_and_sensors_without_estimator_exit_2(capsys):
    assert main(["simulate", "--model", "two_link_arm", "--controller", "passive", "--road", "bump"]) == 2
    assert "channel" in capsys.readouterr().err
    assert main(["simulate", "--controller", "passive", "--sensors", "zs"]) == 2
    assert "none is chosen" in capsys.readouterr().err


def test_a_setpoint_on_some_outputs_keeps_the_scenarios_for_the_others(capsys):
    """--setpoint names one of two flat outputs: the other keeps the scenario's steps (it had been refused as
    missing); a scenario without a reference still needs every output named."""
    import argparse

    from flatmpc.cli._args import setpoint_reference
    from flatmpc.references import Setpoint

    args = argparse.Namespace(setpoint={"y1": [(0.0, 3.0)]}, transition=None)
    base = Setpoint({"y1": 1.0, "y2": [(0.0, 0.5), (2.0, 1.5)]})
    ref = setpoint_reference(args, None, base)
    assert dict(ref.steps) == {"y1": ((0.0, 3.0),), "y2": ((0.0, 0.5), (2.0, 1.5))}
    assert dict(setpoint_reference(args).steps) == {"y1": ((0.0, 3.0),)}  # no scenario reference: as given
