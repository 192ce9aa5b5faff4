"""A block heated by a resistor driven by a voltage (P = V^2 / R), convecting to a 290 K ambient.

Flat output the block temperature: the state map is linear with an offset (the ambient), the input map a
square root, singular at V = 0, where the scenario starts (the voltage limited to 24 V, binding on the way up).
"""
import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint


def build() -> FlatSystem:
    Tb, Th, V = ca.SX.sym("Tb"), ca.SX.sym("Th"), ca.SX.sym("V")
    C1, C2, G12, Ga, R, Ta = (ca.SX.sym(n) for n in ("C1", "C2", "G12", "Ga", "R", "Ta"))
    return FlatSystem(
        name="joule_block",
        states=[Signal(Th, "K", "heater", (280.0, 500.0)), Signal(Tb, "K", "block", (280.0, 420.0))],
        inputs=[Signal(V, "V", "voltage", (0.0, 30.0), limits=(0.0, 24.0))],
        parameters=[Parameter(C1, 200.0, "J/K"), Parameter(C2, 2000.0, "J/K"), Parameter(G12, 5.0, "W/K"),
                    Parameter(Ga, 2.0, "W/K"), Parameter(R, 2.0, "Ohm"), Parameter(Ta, 290.0, "K")],
        dynamics=[(V**2 / R - G12 * (Th - Tb)) / C1, (G12 * (Th - Tb) - Ga * (Tb - Ta)) / C2],
        flat_output=[Tb], output_names=["block"])


def scenario() -> Scenario:
    return Scenario(cost=CostWeights(Q={"Tb": 10.0}, R=1e3), Ts=10.0, Np=20, duration=3000.0,
                    x0={"Th": 290.0, "Tb": 290.0}, reference=Setpoint({"block": [(0.0, 290.0), (100.0, 340.0)]}),
                    limits={"V": (0.0, 24.0)}, input_hold="zoh")
