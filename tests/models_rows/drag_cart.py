"""A cart against smooth quadratic air drag, pushed by a previewed gust (a test model for the C step with rows).

States: position p [m], speed v [m/s]; input: drive force F [N]; disturbance: gust force w [N]::

    m v' = F - c v sqrt(v^2 + v0^2) - w

Flat output the position (relative degree 2): the state map is linear (z = (p, v)), the input map
F = m v_flat + c v sqrt(v^2 + v0^2) + w is not, so the within-sample feedback varies with the speed and
MPC-DF re-discretizes its hold along the plan. ``scenario()``: from 0.4 m back to the origin while a
(1 - cos) gust of 40 N passes; the force limited to +-60 N (hard), the speed to +-0.5 m/s (soft).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.roads.bump import Bump


def build() -> FlatSystem:
    p, v, F, w = (ca.SX.sym(n) for n in ("p", "v", "F", "w"))
    m, c, v0 = (ca.SX.sym(n) for n in ("m", "c", "v0"))
    return FlatSystem(
        name="drag_cart",
        description="cart with smooth quadratic drag and a gust",
        states=[Signal(p, "m", "position", (-2.0, 2.0)), Signal(v, "m/s", "speed", (-3.0, 3.0))],
        inputs=[Signal(F, "N", "drive force", (-200.0, 200.0), limits=(-60.0, 60.0))],
        disturbances=[Signal(w, "N", "gust force", (-100.0, 100.0))],
        parameters=[Parameter(m, 20.0, "kg"), Parameter(c, 30.0, "N s^2/m^2"), Parameter(v0, 0.05, "m/s")],
        dynamics=[v, (F - c * v * ca.sqrt(v**2 + v0**2) - w) / m],
        flat_output=[p],
        output_names=["position"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"p": 100.0, "v": 1.0}, R=1e-6),
        Ts=0.01, Np=15, duration=2.0,
        x0={"p": 0.4},
        road=Bump(height=40.0, length=0.5, speed=1.0, start=0.6),
        dfff_bandwidth=10.0,
        controller_options={"mpc-df": {"disturbance_model": "preview", "solver": "daqp"}},
        input_hold="zoh",
        limits={"F": (-60.0, 60.0), "v": (-0.5, 0.5)},
        soft_penalty=(1e4, 1e4),
        description="back to the origin through a gust; force +-60 N (hard), speed +-0.5 m/s (soft)",
    )
