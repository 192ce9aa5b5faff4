"""A room heated through its floor slab, in kelvin, with the outdoor temperature a parameter (a linear plant whose
state map has a constant offset: the flat output's derivative carries the ambient's heat flow).

States: slab and room temperatures Ts, Tr [K]; input: heater power P [W]::

    Cs Ts' = P - Gsr (Ts - Tr)
    Cr Tr' = Gsr (Ts - Tr) - Ga (Tr - Ta)

Flat output Tr (relative degree 2): z = (Tr, Tr'), Tr' = (Gsr (Ts - Tr) - Ga (Tr - Ta)) / Cr, so
z = M x + z0 with z0 = (0, Ga Ta / Cr): x = S (z - z0), exact. ``scenario()``: held at 293 K, a step to 297 K at
600 s that puts the heater on its 1.5 kW limit, then back to 292 K at 4000 s, the slab
soft-limited to 298.5 K (a limit on a state that binds on the way up).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint


def build() -> FlatSystem:
    Ts, Tr, P = (ca.SX.sym(n) for n in ("Ts", "Tr", "P"))
    Cs, Cr, Gsr, Ga, Ta = (ca.SX.sym(n) for n in ("Cs", "Cr", "Gsr", "Ga", "Ta"))
    return FlatSystem(
        name="wall_room",
        description="a room heated through its floor slab, ambient a parameter",
        states=[Signal(Ts, "K", "slab temperature", (260.0, 340.0)),
                Signal(Tr, "K", "room temperature", (260.0, 320.0))],
        inputs=[Signal(P, "W", "heater", (-5000.0, 5000.0), limits=(0.0, 1500.0))],
        parameters=[Parameter(Cs, 2.0e6, "J/K", positive=True), Parameter(Cr, 6.0e5, "J/K", positive=True),
                    Parameter(Gsr, 150.0, "W/K", positive=True), Parameter(Ga, 60.0, "W/K", positive=True),
                    Parameter(Ta, 275.0, "K", positive=True)],
        dynamics=[(P - Gsr * (Ts - Tr)) / Cs, (Gsr * (Ts - Tr) - Ga * (Tr - Ta)) / Cr],
        flat_output=[Tr],
        output_names=["room"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"Tr": 100.0}, R=1e-5),
        Ts=30.0, Np=20, duration=9000.0,
        x0={"Ts": 297.0, "Tr": 293.0},
        reference=Setpoint({"room": [(0.0, 293.0), (600.0, 297.0), (4000.0, 292.0)]}),
        dfff_bandwidth=2e-3,
        controller_options={"mpc-df": {"solver": "daqp"}},
        input_hold="zoh",
        limits={"P": (0.0, 1500.0), "Ts": (260.0, 298.5)},
        description=("room steps 293 -> 297 -> 292 K; heater within [0, 1.5] kW (binds), "
                     "slab soft below 298.5 K (binds)"),
    )
