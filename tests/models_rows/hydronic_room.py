"""A room heated through a floor slab by hot water, in kelvin, the outdoor temperature a parameter: a state map
with a constant offset and an input map that is not linear (the valve's heat flow depends on the slab).

States: slab and room temperatures Ts, Tr [K]; input: valve opening s [-], the heat flow into the slab
Kv s (Tw - Ts) from supply water at Tw::

    Cs Ts' = Kv s (Tw - Ts) - Gsr (Ts - Tr)
    Cr Tr' = Gsr (Ts - Tr) - Ga (Tr - Ta)

Flat output Tr (relative degree 2): z = (Tr, Tr') with z = M x + z0, z0 = (0, Ga Ta / Cr); the input map
s = (Cs Cr v / Gsr - ...) / (Kv (Tw - Ts)) varies with the slab, so the within-sample feedback of the held
valve moves along the plan (re-discretized there). ``scenario()``: a 4 K step up that opens the valve fully
(s = 1), then a step down that shuts it (s = 0); the slab soft-limited to 299 K (it binds on the way up).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint


def build() -> FlatSystem:
    Ts, Tr, s = (ca.SX.sym(n) for n in ("Ts", "Tr", "s"))
    Cs, Cr, Gsr, Ga, Ta, Kv, Tw = (ca.SX.sym(n) for n in ("Cs", "Cr", "Gsr", "Ga", "Ta", "Kv", "Tw"))
    return FlatSystem(
        name="hydronic_room",
        description="a room heated through its slab by a hot-water valve, ambient a parameter",
        states=[Signal(Ts, "K", "slab temperature", (270.0, 320.0)),
                Signal(Tr, "K", "room temperature", (270.0, 310.0))],
        inputs=[Signal(s, "1", "valve opening", (-1.0, 2.0), limits=(0.0, 1.0))],
        parameters=[Parameter(Cs, 2.0e6, "J/K", positive=True), Parameter(Cr, 6.0e5, "J/K", positive=True),
                    Parameter(Gsr, 150.0, "W/K", positive=True), Parameter(Ga, 60.0, "W/K", positive=True),
                    Parameter(Ta, 275.0, "K", positive=True), Parameter(Kv, 60.0, "W/K", positive=True),
                    Parameter(Tw, 335.0, "K", positive=True)],
        dynamics=[(Kv * s * (Tw - Ts) - Gsr * (Ts - Tr)) / Cs, (Gsr * (Ts - Tr) - Ga * (Tr - Ta)) / Cr],
        flat_output=[Tr],
        output_names=["room"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"Tr": 100.0}, R=10.0),
        Ts=30.0, Np=20, duration=9000.0,
        x0={"Ts": 297.0, "Tr": 293.0},
        reference=Setpoint({"room": [(0.0, 293.0), (600.0, 297.0), (4000.0, 292.0)]}),
        dfff_bandwidth=2e-3,
        controller_options={"mpc-df": {"solver": "daqp"}},
        input_hold="zoh",
        limits={"s": (0.0, 1.0), "Ts": (270.0, 299.0)},
        description=("room steps 293 -> 297 -> 292 K; valve within [0, 1] (binds both ways), "
                     "slab soft below 299 K (binds)"),
    )
