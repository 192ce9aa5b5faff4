"""Two carts on a 20 degree incline, coupled by a spring, each pushed by its own motor (MIMO, linear state map;
a test model of the rows export: soft speed rows whose L2 penalty dominates the QP's conditioning).

Natural coordinates: positions p1, p2 [m] along the slope, speeds w1, w2 [m/s]; inputs the motor forces
F1, F2 [N]; a previewed gust force d [N] on cart 2::

    m1 w1' = F1 - k1 p1 - k12 (p1 - p2) - c w1 - cq w1 sqrt(w1^2 + e^2) - m1 g sin(a)
    m2 w2' = F2 - k12 (p2 - p1) - c w2 - cq w2 sqrt(w2^2 + e^2) - m2 g sin(a) + d

Flat outputs p1, p2 (relative degree 2 each): state map linear, input map nonlinear (quadratic drag)
with a large offset (holding both carts at rest on the slope takes ~ m g sin(a) = 33.5 N and 50 N).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.roads.bump import Bump
from flatmpc.system import Quantity


def build() -> FlatSystem:
    p1, w1, p2, w2, F1, F2, d = (ca.SX.sym(n) for n in ("p1", "w1", "p2", "w2", "F1", "F2", "d"))
    m1, m2, k1, k12, c, cq, g, a = (ca.SX.sym(n) for n in ("m1", "m2", "k1", "k12", "c", "cq", "g", "a"))
    e = 0.05
    drag1 = c * w1 + cq * w1 * ca.sqrt(w1**2 + e**2)
    drag2 = c * w2 + cq * w2 * ca.sqrt(w2**2 + e**2)
    return FlatSystem(
        name="two_carts",
        description="two carts on an incline coupled by a spring, one motor each",
        states=[Signal(p1, "m", "cart 1 position", (-1.0, 1.0)), Signal(w1, "m/s", "cart 1 speed", (-2.0, 2.0)),
                Signal(p2, "m", "cart 2 position", (-1.0, 1.0)), Signal(w2, "m/s", "cart 2 speed", (-2.0, 2.0))],
        inputs=[Signal(F1, "N", "motor 1 force", (-200.0, 200.0), limits=(0.0, 80.0)),
                Signal(F2, "N", "motor 2 force", (-200.0, 200.0), limits=(0.0, 90.0))],
        disturbances=[Signal(d, "N", "gust force on cart 2", (-40.0, 40.0))],
        parameters=[Parameter(m1, 10.0, "kg", "cart 1 mass", positive=True),
                    Parameter(m2, 15.0, "kg", "cart 2 mass", positive=True),
                    Parameter(k1, 50.0, "N/m", "wall spring", positive=True),
                    Parameter(k12, 200.0, "N/m", "coupling spring", positive=True),
                    Parameter(c, 2.0, "N s/m", "viscous friction", positive=True),
                    Parameter(cq, 5.0, "N s^2/m^2", "quadratic drag", positive=True),
                    Parameter(g, 9.81, "m/s^2", "gravity", positive=True),
                    Parameter(a, 0.349, "rad", "incline", positive=True)],
        dynamics=[w1, (F1 - k1 * p1 - k12 * (p1 - p2) - drag1 - m1 * g * ca.sin(a)) / m1,
                  w2, (F2 - k12 * (p2 - p1) - drag2 - m2 * g * ca.sin(a) + d) / m2],
        flat_output=[p1, p2],
        output_names=["pos1", "pos2"],
        quantities=[Quantity("spring_force", k12 * (p1 - p2), "N", "coupling spring force"),
                    Quantity("total_force", F1 + F2, "N", "sum of the motor forces")],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"p1": 1e3, "w1": 1.0, "p2": 1e3, "w2": 1.0}, R=1e-6),
        Ts=0.01, Np=20, duration=3.0,
        x0={"p1": 0.6, "p2": -0.5},
        road=Bump(height=30.0, length=0.5, speed=1.0, start=1.5),
        dfff_bandwidth=5.0,
        controller_options={"mpc-df": {"disturbance_model": "preview", "solver": "daqp"}},
        input_hold="zoh",
        limits={"F1": (0.0, 80.0), "F2": (0.0, 90.0), "w2": (-0.6, 0.6)},
        soft_penalty=(1e4, 1e4),
        description="both carts back to 0 from 0.6 / -0.5 m on the slope; forces 0..80 / 0..90 N (hard, binding), "
        "cart 2 speed +-0.6 m/s (soft); a 30 N gust at 1.5 s",
    )
