"""Two tanks in series, filled through an equal-percentage valve, with a constant side inflow into tank 2.

States: levels h1, h2 [m]; input: valve opening s [-]; valve flow Q = Qmax Rv^(s - 1) (equal-percentage law):

    A1 h1' = Qmax Rv^(s - 1) - (h1 - h2) / R12
    A2 h2' = (h1 - h2) / R12 + q0 - h2 / R2

Flat output h2 (relative degree 2): the state map is linear with an offset (q0), the input map a logarithm
(s = 1 + ln(Q / Qmax) / ln(Rv)). Written for a new-user trial of the offset maps; MPC-DF takes its exact path on it.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint

A1, A2, QMAX, RV, R12, R2, Q0 = 0.5, 0.5, 2e-3, 30.0, 500.0, 1000.0, 3e-4


def build() -> FlatSystem:
    h1, h2, s = (ca.SX.sym(n) for n in ("h1", "h2", "s"))
    a1, a2, qmax, rv, r12, r2, q0 = (ca.SX.sym(n) for n in ("A1", "A2", "Qmax", "Rv", "R12", "R2", "q0"))
    return FlatSystem(
        name="valve_tanks",
        description="two tanks in series fed by an equal-percentage valve, constant side inflow",
        states=[Signal(h1, "m", "tank 1 level", (0.05, 3.0)),
                Signal(h2, "m", "tank 2 level", (0.05, 3.0))],
        inputs=[Signal(s, "1", "valve opening", (-0.5, 1.5), limits=(0.0, 1.0))],
        parameters=[Parameter(a1, A1, "m^2", positive=True), Parameter(a2, A2, "m^2", positive=True),
                    Parameter(qmax, QMAX, "m^3/s", positive=True), Parameter(rv, RV, "1", positive=True),
                    Parameter(r12, R12, "s/m^2", positive=True), Parameter(r2, R2, "s/m^2", positive=True),
                    Parameter(q0, Q0, "m^3/s", positive=True)],
        dynamics=[(qmax * rv ** (s - 1) - (h1 - h2) / r12) / a1,
                  ((h1 - h2) / r12 + q0 - h2 / r2) / a2],
        flat_output=[h2],
        output_names=["level2"],
    )


def _rest(h2: float) -> dict:
    q = h2 / R2 - Q0
    return {"h1": h2 + R12 * q, "h2": h2}


def scenario() -> Scenario:
    # held at 1.0 m (valve 0.69), raised to 1.5 m at 50 s (the valve opens fully), lowered to 0.8 m at 1000 s
    # (the valve shuts to its minimum); tank 1 soft-limited below 2.2 m (binds on the way up).
    return Scenario(
        cost=CostWeights(Q={"h2": 1e3}, R=1e5),
        Ts=5.0, Np=30, duration=2000.0,
        x0=_rest(1.0),
        reference=Setpoint({"level2": [(0.0, 1.0), (50.0, 1.5), (1000.0, 0.8)]}),
        dfff_bandwidth=0.02,
        input_hold="zoh",
        limits={"s": (0.0, 1.0), "h1": (0.05, 2.2)},
        description="level 1.0 -> 1.5 -> 0.8 m; valve in [0, 1] (binds both ways); tank 1 soft below 2.2 m",
    )
