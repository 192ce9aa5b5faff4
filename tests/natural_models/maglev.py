"""Magnetic levitation of a steel ball below an electromagnet (a test model).

States: air gap x [m] (growing downwards), ball velocity v [m/s], coil current i [A]; input: coil
voltage u [V]::

    x'' = g - (k / m) i^2 / x^2
    L i' = u - R i

Flat output x (relative degree 3). The state map needs ``i = x sqrt(m (g - x'') / k)``: the
current's sign is a branch, chosen by the box (i > 0); the decoupling (proportional to i / x^2)
vanishes at i = 0, so the box keeps i away from 0. Operating point x = 1 cm, i = 0.70 A.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint


def build() -> FlatSystem:
    x, v, i, u = (ca.SX.sym(n) for n in ("x", "v", "i", "u"))
    k, m, g, R, L = (ca.SX.sym(n) for n in ("k", "m", "g", "R", "L"))
    return FlatSystem(
        name="maglev",
        description="magnetic levitation, flat output the air gap",
        states=[
            Signal(x, "m", "air gap", (0.004, 0.02)),
            Signal(v, "m/s", "ball velocity", (-0.3, 0.3)),
            Signal(i, "A", "coil current", (0.2, 2.5)),
        ],
        inputs=[Signal(u, "V", "coil voltage", (0.0, 30.0), limits=(0.0, 30.0))],
        parameters=[
            Parameter(k, 1.0e-4, "N m^2/A^2"), Parameter(m, 0.05, "kg"), Parameter(g, 9.81, "m/s^2"),
            Parameter(R, 10.0, "ohm"), Parameter(L, 0.05, "H"),
        ],
        dynamics=[v, g - (k / m) * i**2 / x**2, (u - R * i) / L],
        flat_output=[x],
        output_names=["gap"],
    )


def scenario() -> Scenario:
    i0 = 0.01 * (0.05 * 9.81 / 1.0e-4) ** 0.5
    return Scenario(
        cost=CostWeights(Q={"x": 1e6, "v": 100.0, "i": 1.0}, R=1e-4),
        Ts=0.002, Np=20, duration=0.5,
        x0={"x": 0.012, "v": 0.0, "i": i0},
        dfff_bandwidth=40.0,
        limits={"u": (0.0, 30.0)},
        reference=Setpoint({"gap": 0.01}),
    )
