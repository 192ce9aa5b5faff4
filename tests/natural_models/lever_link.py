"""A link driven by a linear actuator through a lever: the moment arm r cos(theta) vanishes at 90 degrees.

    J theta'' = r cos(theta) F - m g l sin(theta) - b w - Tc tanh(w / ws) + Td

Input F: the actuator force [N], limited to +-150 N; flat output theta. The decoupling r cos(theta) / J
is singular at theta = pi/2, where the input map asks for any force: at 2.4e-4 rad past it, holding the
link takes 8e4 N. ``scenario()``: released at rest just past the singular point, brought to 0.3 rad.
"""

import math

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal


def build() -> FlatSystem:
    th, w, F, Td = ca.SX.sym("theta"), ca.SX.sym("w"), ca.SX.sym("F"), ca.SX.sym("Td")
    J, r, mgl, b, Tc, ws = (ca.SX.sym(n) for n in ("J", "r", "mgl", "b", "Tc", "ws"))
    return FlatSystem(
        name="lever_link",
        description="link through a lever whose moment arm vanishes at 90 degrees, tanh bearing friction",
        states=[Signal(th, "rad", "link angle", (-0.5, 1.8)), Signal(w, "rad/s", "link speed", (-10.0, 10.0))],
        inputs=[Signal(F, "N", "actuator force", (-400.0, 400.0))],
        disturbances=[Signal(Td, "N m", "load torque", (-0.5, 0.5))],
        parameters=[Parameter(J, 0.05, "kg m^2", "link inertia"), Parameter(r, 0.1, "m", "lever arm"),
                    Parameter(mgl, 1.962, "N m", "gravity torque scale"),
                    Parameter(b, 0.01, "N m s/rad", "viscous friction"),
                    Parameter(Tc, 0.3, "N m", "Coulomb friction"),
                    Parameter(ws, 0.02, "rad/s", "friction smoothing speed")],
        dynamics=[w, (r * ca.cos(th) * F - mgl * ca.sin(th) - b * w - Tc * ca.tanh(w / ws) + Td) / J],
        flat_output=[th],
        output_names=["angle"],
    )


def scenario() -> Scenario:
    from flatmpc.references import Setpoint

    return Scenario(
        cost=CostWeights(Q={"theta": 1.0 / 0.01**2, "w": 1.0 / 0.5**2}, R=1.0 / 200.0**2),
        Ts=0.01, Np=20, duration=2.0,
        x0={"theta": math.pi / 2 + 2.4e-4, "w": 0.0},
        road="zero",
        dfff_bandwidth=5.0,
        limits={"F": (-150.0, 150.0)},
        reference=Setpoint({"angle": 0.3}),
        description="released at rest 2.4e-4 rad past the singular point, brought to 0.3 rad, +-150 N",
    )
