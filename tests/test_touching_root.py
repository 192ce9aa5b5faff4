"""An input that acts on the flat output to second order only (P = V^2 / R heating a block): the rest state is
held by V = 0, a root of flat_input - v that touches zero without crossing it. Where the declared range leaves
V = 0 out (0.5 .. 60 V), the setpoint check and the input map's error say that V = 0 would hold it, outside
the range (flatmpc.flatness.no_input), instead of "no V anywhere". And the region warning names each
controller's own terminal option.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flatmpc import FlatSystem, Parameter, Signal
from flatmpc.errors import FlatnessDomainError
from flatmpc.flatness import derive_flatness
from flatmpc.flatness.inverse import solve_beyond_reach
from flatmpc.references import ReferenceInputError, Setpoint, check_reference_in_box

TA = 293.15


def _heater(v_lo: float) -> FlatSystem:
    Th, Tb, V = (ca.SX.sym(n) for n in ("Th", "Tb", "V"))
    Ch, Cb, G, Ga, R = (ca.SX.sym(n) for n in ("Ch", "Cb", "G", "Ga", "R"))
    return FlatSystem(
        name="square_heater",
        states=[Signal(Th, "K", "element", (285.0, 450.0)), Signal(Tb, "K", "block", (285.0, 400.0))],
        inputs=[Signal(V, "V", "voltage", (v_lo, 60.0), limits=(0.0, 48.0))],
        parameters=[Parameter(Ch, 200.0, "J/K", positive=True), Parameter(Cb, 2000.0, "J/K", positive=True),
                    Parameter(G, 5.0, "W/K", positive=True), Parameter(Ga, 2.0, "W/K", positive=True),
                    Parameter(R, 10.0, "Ohm", positive=True)],
        dynamics=[(V**2 / R - G * (Th - Tb)) / Ch, (G * (Th - Tb) - Ga * (Tb - TA)) / Cb],
        flat_output=[Tb], output_names=["temp"])


def test_a_root_of_even_multiplicity_is_found_beyond_the_range() -> None:
    u, v = ca.SX.sym("u"), ca.SX.sym("x")
    f = ca.Function("f", [v, u, ca.SX.sym("d", 0), ca.SX.sym("p", 0)], [(u - 0.2) ** 2])
    got = solve_beyond_reach(f, np.zeros(1), np.zeros(1), np.zeros(0), np.zeros(0), np.array([0.5]), np.array([6.0]))
    assert got is not None and abs(float(got[0]) - 0.2) <= 1e-4, got
    # a residual that never reaches zero: none
    g = ca.Function("g", [v, u, ca.SX.sym("d", 0), ca.SX.sym("p", 0)], [(u - 0.2) ** 2 + 1.0])
    assert solve_beyond_reach(g, np.zeros(1), np.zeros(1), np.zeros(0), np.zeros(0), np.array([0.5]),
                              np.array([6.0])) is None


def test_the_rest_state_outside_the_range_is_named_with_the_input_that_holds_it() -> None:
    maps = derive_flatness(_heater(0.5))
    with pytest.raises(FlatnessDomainError, match=r"u would be V = .*outside the declared range \(V in 0.5 .. 60\)"):
        maps.evaluate_input([TA, TA], [0.0], [])
    with pytest.raises(ReferenceInputError, match=r"temp=293.15 has no V in its range: u would be V = ") as e:
        check_reference_in_box(Setpoint({"temp": TA}), maps)
    assert "even multiplicity" in str(e.value) and "widen the input's range" in str(e.value)
    # inside the range the same setpoint is held (by V = 0)
    check_reference_in_box(Setpoint({"temp": TA}), derive_flatness(_heater(0.0)))


def test_the_region_warning_names_each_controllers_terminal_option(tmp_path) -> None:
    from flatmpc.controllers.registry import region_warning
    from flatmpc.experiment import Experiment

    path = tmp_path / "lag.py"
    path.write_text(
        "import casadi as ca\n"
        "from flatmpc import CostWeights, FlatSystem, Scenario, Signal\n"
        "def build():\n"
        "    x, u = ca.SX.sym('x'), ca.SX.sym('u')\n"
        "    return FlatSystem(name='lag', states=[Signal(x, 'm', 'x', (-1.0, 1.0))],\n"
        "                      inputs=[Signal(u, 'N', 'u', (-1.0, 1.0))], dynamics=[-x + u], flat_output=[x])\n"
        "def scenario():\n"
        "    return Scenario(cost=CostWeights(Q={'x': 1.0}, R=1.0), Ts=0.1, Np=5, duration=1.0, x0={'x': 0.5})\n")
    exp = Experiment.from_model(str(path))
    x = np.array([[0.0], [5.0]])  # beyond its range by more than its width
    assert "terminal_cost='dare'" in region_warning("mpc-df", exp.system, x, "none")
    nmpc = exp.make_controller("nmpc-ipopt")
    msg = region_warning("nmpc-ipopt", exp.system, x, nmpc.terminal_cost, nmpc.terminal_option)
    assert nmpc.terminal_cost == "none" and "its option terminal" in msg and "terminal_cost" not in msg, msg
    r = exp.run(nmpc)
    assert r.metadata["controller_terminal_option"] == nmpc.terminal_option


def test_a_singular_point_at_an_inputs_range_end_is_named_so() -> None:
    """With V's range from 0 the box holds the heater's V = 0: derive names the end of V's range (no other flat
    output removes it) instead of advising another flat output."""
    maps = derive_flatness(_heater(0.0))
    msg = maps.verification.message
    assert "at the end of V's range" in msg and "choose another flat output" not in msg, msg
