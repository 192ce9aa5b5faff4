"""A newcomer's first look: every controller's repr says what it is, and ``simulate`` lists each signal once."""

from __future__ import annotations

import pytest

import flatmpc
from flatmpc.cli import main
from flatmpc.controllers.registry import controller_names


def test_every_controller_has_a_readable_repr() -> None:
    exp = flatmpc.Experiment.from_model("quarter_car", duration=0.05)
    for name in controller_names():
        text = repr(exp.make_controller(name))
        assert " object at 0x" not in text and "quarter_car" in text, (name, text)
    assert "Np=" in repr(exp.make_controller("mpc-df")) and "solver='ipopt'" in repr(exp.make_controller("nmpc-ipopt"))


def test_simulate_lists_an_input_logged_as_a_quantity_once(capsys: pytest.CaptureFixture[str]) -> None:
    # flexible_joint's input tau is also its quantity motor_torque (same signal, same unit)
    assert main(["simulate", "--model", "flexible_joint", "--controller", "dfff", "--duration", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "peak motor_torque" in out and "peak tau " not in out and "rms tau " not in out, out
    # the quarter car's power is not its force, though both vanish for the passive controller
    assert main(["simulate", "--model", "quarter_car", "--controller", "passive", "--duration", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "peak actuator_force" in out and "peak actuator_power" in out and "peak FA " not in out, out
