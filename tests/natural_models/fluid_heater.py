"""A block heated by a hot-fluid flow through a jacket, losing heat by radiation (a singular decoupling).

Natural coordinates: jacket temperature T1 [K], block temperature T2 [K]; input the fluid mass flow q [kg/s]
at the supply temperature Th::

    C1 T1' = q cp (Th - T1) - G (T1 - T2)
    C2 T2' = G (T1 - T2) - epsA sigma (T2^4 - Ta^4)

Flat output T2 (relative degree 2; T2' carries T2^4: nonlinear state map). The decoupling is proportional to
Th - T1: it vanishes when the jacket reaches the supply temperature. ``scenario()``: the jacket 7 K below
supply, a setpoint step up at 10 s (to 696 K) that the flow limit cannot reach: the jacket settles ~1.6 K
below supply, where the decoupling is 0.5 % of its value at the box's cold end.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint
from flatmpc.system import Quantity

SIGMA = 5.670374419e-8


def build() -> FlatSystem:
    T1, T2, q = (ca.SX.sym(n) for n in ("T1", "T2", "q"))
    C1, C2, G, cp, Th, epsA, Ta = (ca.SX.sym(n) for n in ("C1", "C2", "G", "cp", "Th", "epsA", "Ta"))
    return FlatSystem(
        name="fluid_heater",
        description="block heated by a hot-fluid jacket, radiative loss",
        states=[Signal(T1, "K", "jacket temperature", (350.0, 699.9)),
                Signal(T2, "K", "block temperature", (350.0, 699.0))],
        inputs=[Signal(q, "kg/s", "fluid flow", (0.0, 0.5), limits=(0.0, 0.2))],
        parameters=[Parameter(C1, 500.0, "J/K", positive=True), Parameter(C2, 4000.0, "J/K", positive=True),
                    Parameter(G, 200.0, "W/K", positive=True), Parameter(cp, 2000.0, "J/(kg K)", positive=True),
                    Parameter(Th, 700.0, "K", positive=True), Parameter(epsA, 0.05, "m^2", positive=True),
                    Parameter(Ta, 300.0, "K", positive=True)],
        dynamics=[(q * cp * (Th - T1) - G * (T1 - T2)) / C1, (G * (T1 - T2) - epsA * SIGMA * (T2**4 - Ta**4)) / C2],
        flat_output=[T2],
        output_names=["block"],
        quantities=[Quantity("jacket_flux", G * (T1 - T2), "W", "heat into the block")],
    )


def _rest(T2: float) -> dict[str, float]:
    return {"T1": T2 + 0.05 * SIGMA * (T2**4 - 300.0**4) / 200.0, "T2": T2}


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"T1": 0.0, "T2": 1.0}, R=1.0),
        Ts=0.5, Np=20, duration=60.0,
        x0=_rest(690.0),
        dfff_bandwidth=0.1,
        limits={"q": (0.0, 0.2), "jacket_flux": (-1000.0, 1000.0)},
        soft_penalty=(1e5, 1e5),
        reference=Setpoint({"block": [(0.0, 690.0), (10.0, 696.0)]}),
        description="jacket near supply temperature (decoupling near 0); setpoint step up at 10 s",
    )
