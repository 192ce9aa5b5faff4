"""A link swinging under gravity, driven through an elastic joint, with tanh Coulomb friction at the link bearing.

Natural coordinates: link angle q [rad] from hanging down, link speed wq [rad/s], motor angle th [rad],
motor speed wm [rad/s]; input the motor torque tau [N m]::

    JL wq' = k (th - q) - m g l sin(q) - Fc tanh(wq / ws) - b wq
    Jm wm' = tau - k (th - q) - bm wm

Flat output q (relative degree 4). The flat coordinates q'' and q''' carry sin(q), cos(q) and tanh(wq / ws)
with its derivative, so the state map is strongly nonlinear near wq = 0 (ws = 0.02 rad/s: the friction
torque switches over 0.04 rad/s). ``scenario()``: released at rest at 1.2 rad with the motor torque
limited to +-1.2 N m (holding the link there takes 1.83 N m), brought down to 0.
``scenarios()["free"]``: the same without the torque limit, at Np = 30 (at Np = 10, 50 ms, NMPC-IPOPT
diverges too).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.system import Quantity


def build() -> FlatSystem:
    q, wq, th, wm, tau = (ca.SX.sym(n) for n in ("q", "wq", "th", "wm", "tau"))
    JL, Jm, k, mgl, Fc, ws, b, bm = (ca.SX.sym(n) for n in ("JL", "Jm", "k", "mgl", "Fc", "ws", "b", "bm"))
    twist = th - q
    return FlatSystem(
        name="friction_link",
        description="gravity link through an elastic joint with tanh bearing friction",
        states=[Signal(q, "rad", "link angle", (-2.0, 2.0)), Signal(wq, "rad/s", "link speed", (-8.0, 8.0)),
                Signal(th, "rad", "motor angle", (-2.5, 2.5)), Signal(wm, "rad/s", "motor speed", (-15.0, 15.0))],
        inputs=[Signal(tau, "N m", "motor torque", (-5.0, 5.0))],
        parameters=[Parameter(JL, 0.05, "kg m^2", "link inertia", positive=True),
                    Parameter(Jm, 0.005, "kg m^2", "motor inertia", positive=True),
                    Parameter(k, 20.0, "N m/rad", "joint stiffness", positive=True),
                    Parameter(mgl, 1.96, "N m", "gravity torque scale", positive=True),
                    Parameter(Fc, 0.3, "N m", "bearing Coulomb friction", positive=True),
                    Parameter(ws, 0.02, "rad/s", "friction switching speed", positive=True),
                    Parameter(b, 0.005, "N m s", "link viscous friction", positive=True),
                    Parameter(bm, 0.01, "N m s", "motor viscous friction", positive=True)],
        dynamics=[wq, (k * twist - mgl * ca.sin(q) - Fc * ca.tanh(wq / ws) - b * wq) / JL,
                  wm, (tau - k * twist - bm * wm) / Jm],
        flat_output=[q],
        output_names=["angle"],
        quantities=[Quantity("joint_torque", k * twist, "N m", "elastic joint torque"),
                    Quantity("friction_torque", Fc * ca.tanh(wq / ws), "N m", "bearing friction torque")],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"q": 100.0, "wq": 1.0, "th": 1.0, "wm": 0.01}, R=1e-8),
        Ts=0.005, Np=10, duration=1.5,
        x0={"q": 1.2, "wq": 0.0, "th": 1.2, "wm": 0.0},
        dfff_bandwidth=10.0,
        limits={"tau": (-1.2, 1.2)},
        description="released at rest at 1.2 rad, torque +-1.2 N m (hard, binding), brought down to 0",
    )


def scenarios() -> dict[str, Scenario]:
    base = scenario()
    return {"free": Scenario(cost=base.cost, Ts=base.Ts, Np=30, duration=base.duration, x0=base.x0,
                             dfff_bandwidth=base.dfff_bandwidth,
                             description="released at rest at 1.2 rad, no torque limit, Np = 30")}
