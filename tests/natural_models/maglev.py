"""Magnetic levitation of a steel ball below an electromagnet (a test model).

States: air gap x [m] (growing downwards), ball velocity v [m/s], coil current i [A]; input: coil
voltage u [V]::

    x'' = g - (k / m) i^2 / x^2
    L i' = u - R i

Flat output x (relative degree 3). The state map needs ``i = x sqrt(m (g - x'') / k)``: the
current's sign is a branch, chosen by the box (i > 0); the decoupling (proportional to i / x^2)
vanishes at i = 0, so the box keeps i away from 0. Operating point x = 1 cm, i = 0.70 A.

``scenarios()["coil_start"]``: the ball released at a 12 mm gap just as the coil is switched on,
at a coil current of 1 mA, where the decoupling is 4e-5 of its largest value over the box (the
start lies outside the box, which begins at 0.2 A); the controller must build the current up
before the ball falls away, then lift it to 1 cm. At exactly i = 0 the decoupling is zero: NMPC-IPOPT's
solves fail there and the controllers' singularity guards hold the last input (0 V), so that no
controller lifts the ball from there; from 1 mA NMPC-IPOPT lifts it at Np = 10, 20 and 50.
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


def scenarios() -> dict[str, Scenario]:
    return {
        "coil_start": Scenario(
            # velocity weighted 10x the default scenario: with 100, NMPC-IPOPT at Np = 10 (20 ms) drops the ball
            cost=CostWeights(Q={"x": 1e6, "v": 1e3, "i": 1.0}, R=1e-4),
            Ts=0.002, Np=20, duration=0.3,
            x0={"x": 0.012, "v": 0.0, "i": 1.0e-3},
            dfff_bandwidth=40.0,
            limits={"u": (0.0, 30.0)},
            reference=Setpoint({"gap": 0.01}),
            description="coil switched on at t = 0 (i = 1 mA: the decoupling nearly vanishes), ball at 12 mm, "
            "lifted to 1 cm",
        )
    }
