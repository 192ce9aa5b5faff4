"""Two coupled tanks, each filled through its own equal-percentage valve (MIMO, a test model).

States: levels h1, h2 [m]; inputs: valve openings s1, s2 [-]; valve flows Q_j = Qmax_j Rv^(s_j - 1)::

    A1 h1' = Qmax1 Rv^(s1 - 1) - (h1 - h2) / R12 - h1 / R1
    A2 h2' = Qmax2 Rv^(s2 - 1) + (h1 - h2) / R12 - h2 / R2

Flat outputs h1, h2 (relative degree 1 each): the state map is the identity; each input map a logarithm of a flow
affine in the levels and the chain's inputs (s_j = 1 + ln(Q_j / Qmax_j) / ln(Rv)), so that MPC-DF's valve rows are
exact on the flows (controllers/mpc_df/monotone_rows.py). ``scenario()``: both levels raised from 1.0 m (the first
valve opens fully, binding), then both lowered, to 1.2 and 1.0 m (the first valve shuts: its
lower limit binds).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint

A1, A2, QM1, QM2, RV, R12, R1, R2 = 0.8, 0.5, 4e-3, 3e-3, 40.0, 400.0, 800.0, 900.0


def build() -> FlatSystem:
    h1, h2, s1, s2 = (ca.SX.sym(n) for n in ("h1", "h2", "s1", "s2"))
    a1, a2, q1, q2, rv, r12, r1, r2 = (ca.SX.sym(n) for n in ("A1", "A2", "Qmax1", "Qmax2", "Rv", "R12", "R1", "R2"))
    return FlatSystem(
        name="valve_pair",
        description="two coupled tanks, each fed by an equal-percentage valve",
        states=[Signal(h1, "m", "tank 1 level", (0.05, 3.0)), Signal(h2, "m", "tank 2 level", (0.05, 3.0))],
        inputs=[Signal(s1, "1", "valve 1 opening", (-0.5, 1.5), limits=(0.0, 1.0)),
                Signal(s2, "1", "valve 2 opening", (-0.5, 1.5), limits=(0.0, 1.0))],
        parameters=[Parameter(a1, A1, "m^2", positive=True), Parameter(a2, A2, "m^2", positive=True),
                    Parameter(q1, QM1, "m^3/s", positive=True), Parameter(q2, QM2, "m^3/s", positive=True),
                    Parameter(rv, RV, "1", positive=True), Parameter(r12, R12, "s/m^2", positive=True),
                    Parameter(r1, R1, "s/m^2", positive=True), Parameter(r2, R2, "s/m^2", positive=True)],
        dynamics=[(q1 * rv ** (s1 - 1) - (h1 - h2) / r12 - h1 / r1) / a1,
                  (q2 * rv ** (s2 - 1) + (h1 - h2) / r12 - h2 / r2) / a2],
        flat_output=[h1, h2],
        output_names=["level1", "level2"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"h1": 1e3, "h2": 1e3}, R=1e4),
        Ts=5.0, Np=20, duration=1500.0,
        x0={"h1": 1.0, "h2": 1.0},
        reference=Setpoint({"level1": [(0.0, 1.0), (50.0, 1.8), (700.0, 1.2)],
                            "level2": [(0.0, 1.0), (50.0, 1.4), (700.0, 1.0)]}),
        dfff_bandwidth=0.02,
        input_hold="zoh",
        limits={"s1": (0.0, 1.0), "s2": (0.0, 1.0)},
        description="levels 1.0 -> (1.8, 1.4) m -> (1.2, 1.0) m; valve 1 binds open, then shut",
    )
