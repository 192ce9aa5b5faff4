"""Two thermal zones in kelvin, each with its own heater limited to [0, Pmax] (a linear plant far from zero: a
test model of the C step with rows for a constant within-sample feedback, MIMO).

States: zone temperatures T1, T2 [K]; inputs: heater powers P1, P2 [W]::

    C1 T1' = P1 - g1 (T1 - Ta) - g12 (T1 - T2)
    C2 T2' = P2 - g2 (T2 - Ta) - g12 (T2 - T1)

Flat outputs T1, T2 (relative degree 1 each): the state map is the identity, the input map affine with the
ambient Ta = 288 K in its offset. ``scenario()``: held at 300 / 296 K, stepped to 306 / 295 K at 60 s: heater 1
saturates at Pmax = 400 W on the way up, heater 2 at 0 W on the way down (both limits bind).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint


def build() -> FlatSystem:
    T1, T2, P1, P2 = (ca.SX.sym(n) for n in ("T1", "T2", "P1", "P2"))
    C1, C2, g1, g2, g12, Ta = (ca.SX.sym(n) for n in ("C1", "C2", "g1", "g2", "g12", "Ta"))
    return FlatSystem(
        name="thermal_zones",
        description="two coupled thermal zones with heaters",
        states=[Signal(T1, "K", "zone 1 temperature", (250.0, 350.0)),
                Signal(T2, "K", "zone 2 temperature", (250.0, 350.0))],
        inputs=[Signal(P1, "W", "heater 1", (-2000.0, 2000.0), limits=(0.0, 400.0)),
                Signal(P2, "W", "heater 2", (-2000.0, 2000.0), limits=(0.0, 400.0))],
        parameters=[Parameter(C1, 8.0e3, "J/K", positive=True), Parameter(C2, 6.0e3, "J/K", positive=True),
                    Parameter(g1, 12.0, "W/K", positive=True), Parameter(g2, 10.0, "W/K", positive=True),
                    Parameter(g12, 5.0, "W/K", positive=True), Parameter(Ta, 288.0, "K", positive=True)],
        dynamics=[(P1 - g1 * (T1 - Ta) - g12 * (T1 - T2)) / C1, (P2 - g2 * (T2 - Ta) - g12 * (T2 - T1)) / C2],
        flat_output=[T1, T2],
        output_names=["zone1", "zone2"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"T1": 10.0, "T2": 10.0}, R=1e-4),
        Ts=2.0, Np=20, duration=400.0,
        x0={"T1": 300.0, "T2": 296.0},
        reference=Setpoint({"zone1": [(0.0, 300.0), (60.0, 306.0)], "zone2": [(0.0, 296.0), (60.0, 295.0)]}),
        dfff_bandwidth=0.05,
        controller_options={"mpc-df": {"solver": "daqp"}},
        input_hold="zoh",
        limits={"P1": (0.0, 400.0), "P2": (0.0, 400.0)},
        description="a step up in zone 1 and down in zone 2; heaters within [0, 400] W (hard, both bind)",
    )
