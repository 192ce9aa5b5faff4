"""Two carts coupled by a spring, each pushed by its own limited motor, a previewed gust on the second (a linear
plant, MIMO with a disturbance: a test model of the C step with rows for a constant within-sample feedback).

States: positions p1, p2 [m], speeds w1, w2 [m/s]; inputs: the motor forces F1, F2 [N]; disturbance: a gust
force d [N] on cart 2::

    m1 w1' = F1 - k1 p1 - k12 (p1 - p2) - c w1
    m2 w2' = F2 - k12 (p2 - p1) - c w2 + d

Flat outputs p1, p2 (relative degree 2 each): the state map is the identity, the input map affine with d in
it, so the u-held prediction has the drift of the previewed gust. ``scenario()``: both carts from rest to
0.15 / -0.1 m while a (1 - cos) gust of 30 N passes; the forces limited to +-25 N (hard, both bind), the
speeds to +-0.6 m/s (soft).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint
from flatmpc.roads.bump import Bump


def build() -> FlatSystem:
    p1, p2, w1, w2, F1, F2, d = (ca.SX.sym(n) for n in ("p1", "p2", "w1", "w2", "F1", "F2", "d"))
    m1, m2, k1, k12, c = (ca.SX.sym(n) for n in ("m1", "m2", "k1", "k12", "c"))
    return FlatSystem(
        name="linear_carts",
        description="two spring-coupled carts with their own motors and a gust",
        states=[Signal(p1, "m", "cart 1 position", (-2.0, 2.0)), Signal(p2, "m", "cart 2 position", (-2.0, 2.0)),
                Signal(w1, "m/s", "cart 1 speed", (-3.0, 3.0)), Signal(w2, "m/s", "cart 2 speed", (-3.0, 3.0))],
        inputs=[Signal(F1, "N", "motor 1", (-200.0, 200.0), limits=(-25.0, 25.0)),
                Signal(F2, "N", "motor 2", (-200.0, 200.0), limits=(-25.0, 25.0))],
        disturbances=[Signal(d, "N", "gust on cart 2", (-100.0, 100.0))],
        parameters=[Parameter(m1, 4.0, "kg"), Parameter(m2, 6.0, "kg"), Parameter(k1, 30.0, "N/m"),
                    Parameter(k12, 60.0, "N/m"), Parameter(c, 3.0, "N s/m")],
        dynamics=[w1, w2, (F1 - k1 * p1 - k12 * (p1 - p2) - c * w1) / m1,
                  (F2 - k12 * (p2 - p1) - c * w2 + d) / m2],
        flat_output=[p1, p2],
        output_names=["cart1", "cart2"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"p1": 200.0, "p2": 200.0, "w1": 1.0, "w2": 1.0}, R=1e-4),
        Ts=0.02, Np=15, duration=3.0,
        reference=Setpoint({"cart1": [(0.0, 0.0), (0.1, 0.15)], "cart2": [(0.0, 0.0), (0.1, -0.1)]}),
        road=Bump(height=30.0, length=0.5, speed=1.0, start=1.5),
        dfff_bandwidth=5.0,
        controller_options={"mpc-df": {"disturbance_model": "preview", "solver": "daqp"}},
        input_hold="zoh",
        limits={"F1": (-25.0, 25.0), "F2": (-25.0, 25.0), "w1": (-0.6, 0.6), "w2": (-0.6, 0.6)},
        description="both carts to new positions through a gust; forces +-25 N (hard), speeds +-0.6 m/s (soft)",
    )
