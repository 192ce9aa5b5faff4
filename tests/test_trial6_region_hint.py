"""A run that left its operating region says what to try when MPC-DF's horizon ends without a terminal cost.

On a trolley-winch crane of our own (load 20 m below, 9 s pendulum period) MPC-DF at Np = 50, Ts = 20 ms
(a 1 s horizon) with the default terminal_cost='none' swung the load out until the trolley left its range;
with terminal_cost='dare' it settled both load coordinates in 4 s. The message named only the state.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from flatmpc import FlatSystem, Signal
from flatmpc.controllers.registry import region_warning


def _cart() -> FlatSystem:
    x, v, F = ca.SX.sym("x"), ca.SX.sym("v"), ca.SX.sym("F")
    return FlatSystem(name="t6_cart", states=[Signal(x, "m", "position", (0.0, 10.0)),
                                              Signal(v, "m/s", "velocity", (-3.0, 3.0))],
                      inputs=[Signal(F, "N", "force", (-1e3, 1e3))], dynamics=[v, F / 100.0], flat_output=[x])


def _lost() -> np.ndarray:
    X = np.zeros((5, 2))
    X[:, 0] = 5.0
    X[-1, 1] = -10.3                     # 7.3 m/s below a 6 m/s wide range
    return X


def test_no_terminal_cost_adds_the_remedy() -> None:
    msg = region_warning("mpc-df", _cart(), _lost(), "none")
    assert msg is not None and "v reached -10.3 m/s" in msg
    assert "terminal_cost='dare'" in msg and "longer Np" in msg


def test_other_terminal_costs_and_other_controllers_say_only_what_left() -> None:
    for tc in ("dare", None):
        msg = region_warning("c", _cart(), _lost(), tc)
        assert msg is not None and "terminal_cost" not in msg
    assert region_warning("mpc-df", _cart(), np.full((5, 2), 1.0), "none") is None
