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
