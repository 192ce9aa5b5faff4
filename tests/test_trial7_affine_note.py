"""An exactly solved state map with a constant offset is linear, x = S z + Dr dbar + x0; one with coefficients in dbar
says why it is not.

Systems of this file: a room heated through its wall (two temperatures in kelvin, ambient a parameter), the same
room with the ambient as a disturbance (no offset: linear), and a tank whose outflow coefficient is a disturbance.
"""

import casadi as ca
import numpy as np
import pytest

import flatmpc
from flatmpc.errors import ConfigurationError
from flatmpc.system import FlatSystem, Parameter, Signal


def _room(ambient_as_disturbance: bool) -> FlatSystem:
    Tw, Tr, Q = ca.SX.sym("Tw"), ca.SX.sym("Tr"), ca.SX.sym("Q")
    Cw, Cr, G, Ga = (ca.SX.sym(n) for n in ("Cw", "Cr", "G", "Ga"))
    params = [Parameter(Cw, 2e5, "J/K", positive=True), Parameter(Cr, 1e5, "J/K", positive=True),
              Parameter(G, 40.0, "W/K", positive=True), Parameter(Ga, 20.0, "W/K", positive=True)]
    if ambient_as_disturbance:
        Ta = ca.SX.sym("Ta")
        extra = {"disturbances": [Signal(Ta, "K", "ambient", (250.0, 300.0))]}
    else:
        Ta = ca.SX.sym("Ta")
        params.append(Parameter(Ta, 273.15, "K", positive=True))
        extra = {}
    return FlatSystem(
        name="room", states=[Signal(Tw, "K", "wall", (270.0, 330.0)), Signal(Tr, "K", "room", (270.0, 310.0))],
        inputs=[Signal(Q, "W", "heater", (0.0, 3000.0))], parameters=params,
        dynamics=[(Q - G * (Tw - Tr)) / Cw, (G * (Tw - Tr) - Ga * (Tr - Ta)) / Cr],
        flat_output=[Tr], output_names=["room"], **extra)


def test_a_constant_offset_is_carried_as_the_linear_maps_offset():
    maps = flatmpc.derive_flatness(_room(ambient_as_disturbance=False))
    assert maps.state_map_kind == "linear"
    assert "constant offset x0 = -S g(0, p) = [-136.6, 0]" in maps.state_map_note  # Tw = -Ga Ta / G at Tr = 0
    assert "depend on dbar" not in maps.state_map_note
    S, _ = maps.state_map_matrices()
    np.testing.assert_allclose(maps.state_map_offset(), [-20.0 * 273.15 / 40.0, 0.0], rtol=1e-12)
    assert S.shape == (2, 2)


def test_the_same_room_with_the_ambient_as_a_disturbance_is_linear():
    maps = flatmpc.derive_flatness(_room(ambient_as_disturbance=True))
    assert maps.state_map_kind == "linear"
    S, Dr = maps.state_map_matrices()
    assert S.shape == (2, 2) and Dr.shape[0] == 2


def test_coefficients_in_dbar_are_named_as_the_reason():
    h1, h2, q, k = ca.SX.sym("h1"), ca.SX.sym("h2"), ca.SX.sym("q"), ca.SX.sym("k")
    A1, A2, c = ca.SX.sym("A1"), ca.SX.sym("A2"), ca.SX.sym("c")
    system = FlatSystem(
        name="tanks", states=[Signal(h1, "m", "upper level", (0.1, 2.0)), Signal(h2, "m", "lower level", (0.1, 2.0))],
        inputs=[Signal(q, "m^3/s", "inflow", (0.0, 1.0))],
        disturbances=[Signal(k, "m^2/s", "upper outflow coefficient", (0.1, 0.5))],
        parameters=[Parameter(A1, 1.5, "m^2", positive=True), Parameter(A2, 2.0, "m^2", positive=True),
                    Parameter(c, 0.2, "m^2/s", positive=True)],
        dynamics=[(q - k * h1) / A1, (k * h1 - c * h2) / A2], flat_output=[h2], output_names=["level"])
    maps = flatmpc.derive_flatness(system)
    assert maps.state_map_kind == "affine"
    assert "coefficients that depend on dbar" in maps.state_map_note
    assert "constant offset" not in maps.state_map_note
    with pytest.raises(ConfigurationError, match="depend on dbar"):
        maps.state_map_offset()


def test_a_constant_mimo_decoupling_is_not_called_1_of_the_largest():
    T1, T2, Q1, Q2 = (ca.SX.sym(n) for n in ("T1", "T2", "Q1", "Q2"))
    system = FlatSystem(
        name="two_rooms", states=[Signal(T1, "K", "room 1", (270.0, 310.0)), Signal(T2, "K", "room 2", (270.0, 310.0))],
        inputs=[Signal(Q1, "W", "heater 1", (0.0, 3000.0)), Signal(Q2, "W", "heater 2", (0.0, 3000.0))],
        dynamics=[(Q1 - 50.0 * (T1 - T2)) / 1e5, (Q2 + 50.0 * (T1 - T2)) / 4e5],
        flat_output=[T1, T2], output_names=["room1", "room2"])
    text = str(flatmpc.derive_flatness(system))
    assert "smallest singular value 2.5e-06, the same over the box (constant)" in text   # 1 / 4e5 [K/J]
    assert "of the largest" not in text
