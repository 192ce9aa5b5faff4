"""Single-link robot arm with a flexible joint (Spong 1987), flat output the link angle q1.

M. W. Spong, "Modeling and control of elastic joint robots", ASME J. Dyn. Syst. Meas. Control
109(4):310-319, 1987; also Spong, Hutchinson, Vidyasagar, "Robot Modeling and Control" (Wiley
2006), the single-link flexible-joint example:

    I*q1'' + MgL*sin(q1) + k*(q1 - q2) = 0        (link)
    J*q2'' - k*(q1 - q2) = u                      (motor)

The link angle q1 has relative degree 4 (= nx); its derivatives contain sin(q1) and cos(q1), so
to_flat is not affine in x and from_flat is solved by Newton. No disturbance (nd = 0).
The parameter values are illustrative laboratory-scale values (not from a specific test rig).
"""

from __future__ import annotations

import math

import casadi as ca

from flatmpc.scenario import CostWeights, Scenario
from flatmpc.system import FlatSystem, Parameter, Quantity, Signal

MGL_DEFAULT = 0.8  # link mass x gravity x distance to the centre of mass [N m]
K_DEFAULT = 3.1  # joint stiffness [N m/rad]


def build() -> FlatSystem:
    """The flexible-joint arm with its link angle q1 as flat output."""
    q1, w1, q2, w2 = (ca.SX.sym(n) for n in ("q1", "w1", "q2", "w2"))
    tau = ca.SX.sym("tau")
    I, J, MgL, k = (ca.SX.sym(n) for n in ("I", "J", "MgL", "k"))

    twist = q1 - q2                                       # joint deflection [rad]
    acc_link = (-MgL * ca.sin(q1) - k * twist) / I        # [rad/s^2]
    acc_motor = (k * twist + tau) / J                     # [rad/s^2]

    return FlatSystem(
        name="flexible_joint",
        description="single-link flexible-joint arm (Spong 1987), flat output the link angle",
        states=[
            Signal(q1, "rad", "link angle", (-1.5, 1.5)),
            Signal(w1, "rad/s", "link angular velocity", (-5.0, 5.0)),
            Signal(q2, "rad", "motor angle", (-2.0, 2.0)),
            Signal(w2, "rad/s", "motor angular velocity", (-10.0, 10.0)),
        ],
        inputs=[Signal(tau, "N m", "motor torque", (-2.0, 2.0))],
        parameters=[
            Parameter(I, 0.031, "kg m^2", "link inertia", positive=True),
            Parameter(J, 0.004, "kg m^2", "motor rotor inertia", positive=True),
            Parameter(MgL, MGL_DEFAULT, "N m", "link mass x gravity x distance to the centre of mass",
                      range=(0.0, float("inf"))),
            Parameter(k, K_DEFAULT, "N m/rad", "joint stiffness", positive=True),
        ],
        dynamics=[w1, acc_link, w2, acc_motor],
        flat_output=[q1],
        output_names=["theta"],
        quantities=[
            Quantity("link_angle", q1, "rad", "link angle q1"),
            Quantity("joint_deflection", twist, "rad", "joint deflection q1 - q2"),
            Quantity("link_acceleration", acc_link, "rad/s^2", "link angular acceleration q1''"),
            Quantity("motor_torque", tau, "N m", "motor torque u"),
        ],
    )


def scenario() -> Scenario:
    """Regulate the link from 0.5 rad to 0 in a few seconds.

    v = q1'''' [rad/s^4]; near rest v ~ k/(I*J) * u = 2.5e4 * u, so |v| <= 5e4 is about a 2 N m
    torque budget. Bryson weights: 0.02 rad on the angles, 0.5 rad/s on the velocities.
    """
    q1_0 = 0.5  # initial link angle [rad]
    return Scenario(
        cost=CostWeights(
            Q={"q1": 1.0 / 0.02**2, "w1": 1.0 / 0.5**2, "q2": 1.0 / 0.02**2, "w2": 1.0 / 0.5**2},
            R=1.0 / 5.0e4**2,
        ),
        v_bounds=(-5.0e4, 5.0e4),
        Ts=0.005,
        duration=3.0,
        Np=10,
        x0={"q1": q1_0, "q2": q1_0 + MGL_DEFAULT * math.sin(q1_0) / K_DEFAULT},  # at rest: k (q2 - q1) = MgL sin(q1)
        road=None,
        dfff_bandwidth=10.0,
        description="link-angle regulation from rest at 0.5 rad; weights and bounds are ours",
    )
