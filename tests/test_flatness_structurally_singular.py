"""A candidate flat output whose derivatives leave states undetermined (the decoupling matrix singular everywhere):
``derive_flatness`` refuses it with NotFlatError naming the undetermined unknowns, not with a raw CasADi error.

Two coupled double integrators (each torque acts on both accelerations, as through a mass matrix) with the output
(q1, cos q1): the decoupling matrix is structurally full but singular everywhere, and the second output's derivatives
are functions of q1 and its derivatives, so nothing fixes q2, w2 (the state map's equations are structurally
singular)."""

from __future__ import annotations

import casadi as ca
import pytest

from flatmpc import FlatSystem, Signal
from flatmpc.errors import FlatMPCError, NotFlatError
from flatmpc.flatness.derive import derive_flatness


def _system(second: str) -> FlatSystem:
    q1, w1, q2, w2, t1, t2 = (ca.SX.sym(n) for n in ("q1", "w1", "q2", "w2", "t1", "t2"))
    y2 = ca.cos(q1) if second == "cos" else q2
    return FlatSystem(
        name="two_integrators",
        states=[Signal(q1, "rad", "angle 1", (-1.0, 1.0)), Signal(w1, "rad/s", "rate 1", (-2.0, 2.0)),
                Signal(q2, "rad", "angle 2", (-1.0, 1.0)), Signal(w2, "rad/s", "rate 2", (-2.0, 2.0))],
        inputs=[Signal(t1, "N m", "torque 1", (-5.0, 5.0)), Signal(t2, "N m", "torque 2", (-5.0, 5.0))],
        dynamics=[w1, t1 + 0.5 * t2 - 0.1 * ca.sin(q2), w2, 0.5 * t1 + t2 + 0.1 * ca.sin(q1)],
        flat_output=[q1, y2],
        output_names=["y1", "y2"],
    )


def test_an_output_that_leaves_states_undetermined_is_refused_by_name() -> None:
    with pytest.raises(NotFlatError) as err:
        derive_flatness(_system("cos"))
    msg = str(err.value)
    assert isinstance(err.value, FlatMPCError)
    assert "q2" in msg and "w2" in msg and "choose another flat output" in msg, msg
    assert "Assertion" not in msg and "casadi" not in msg.lower()


def test_the_flat_output_of_the_same_system_derives() -> None:
    maps = derive_flatness(_system("q2"))
    assert maps.state_map_kind in ("linear", "nonlinear")
