"""A model written with Python's math module on CasADi symbols says to use CasADi's functions.

``math.exp(x)`` of an SX symbol is nan (CasADi's ``float()`` of a symbol), so the model's expression holds
the constant nan; the error said to check the numeric values. A trial's heater written with math.exp
(a viscosity law) met it; the message now names the cause and the fix.
"""

from __future__ import annotations

import math

import casadi as ca
import pytest

from flatmpc import FlatSystem, Signal
from flatmpc.errors import ConfigurationError


def test_math_exp_on_a_symbol_names_casadis_exp() -> None:
    T, P = ca.SX.sym("T"), ca.SX.sym("P")
    with pytest.raises(ConfigurationError, match=r"holds the constant nan.*math\.exp\(x\): use CasADi's \(ca\.exp"):
        FlatSystem(name="heater", states=[Signal(T, "K", "temperature", (300.0, 500.0))],
                   inputs=[Signal(P, "W", "power", (0.0, 1e4))],
                   dynamics=[(P - 10.0 * math.exp(T / 400.0) * (T - 300.0)) / 1e4],  # type: ignore[arg-type]
                   flat_output=[T])


def test_a_typo_in_the_scenarios_x0_names_the_model_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """An x0 name that is not a state says it comes from the model file's scenario (not from --x0)."""
    from flatmpc.errors import UnknownOptionError
    from flatmpc.experiment import Experiment

    model = tmp_path / "heater.py"
    model.write_text(
        "import casadi as ca\nfrom flatmpc import CostWeights, FlatSystem, Scenario, Signal\n"
        "def build():\n    T, P = ca.SX.sym('T_w'), ca.SX.sym('P')\n"
        "    return FlatSystem(name='heater', states=[Signal(T, 'K', 'wall', (300.0, 500.0))],\n"
        "                      inputs=[Signal(P, 'W', 'power', (0.0, 1e4))],\n"
        "                      dynamics=[(P - 10.0 * (T - 300.0)) / 1e4],\n"
        "                      flat_output=[T])\n"
        "def scenario():\n    return Scenario(cost=CostWeights(Q={'T_w': 1.0}, R=1e-6), Ts=1.0, Np=5, duration=5.0,\n"
        "                    x0={'Tw': 350.0}, road='zero')\n")
    with pytest.raises(UnknownOptionError, match=r"x0 of the scenario of .*heater\.py 'Tw'; valid: T_w\..*--x0"):
        Experiment.from_model(str(model))
