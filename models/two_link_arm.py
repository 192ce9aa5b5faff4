"""Planar two-link arm in a vertical plane (the "planar elbow manipulator"), flat output (q1, q2).

Spong, Hutchinson, Vidyasagar, "Robot Modeling and Control" (Wiley 2006), Ch. 7 (planar elbow
manipulator); Murray, Li, Sastry, "A Mathematical Introduction to Robotic Manipulation" (CRC
1994), Ch. 4. With h = m2*l1*lc2*sin(q2):

    M(q) q'' + c(q, q') + g(q) = tau
    M = [[m1*lc1^2 + m2*(l1^2 + lc2^2 + 2*l1*lc2*cos(q2)) + I1 + I2,  m2*(lc2^2 + l1*lc2*cos(q2)) + I2],
         [m2*(lc2^2 + l1*lc2*cos(q2)) + I2,                           m2*lc2^2 + I2]]
    c = [-h*(2*q1'*q2' + q2'^2), h*q1'^2]
    g = [(m1*lc1 + m2*l1)*g0*cos(q1) + m2*lc2*g0*cos(q1 + q2), m2*lc2*g0*cos(q1 + q2)]

Angles from the horizontal. M(q) is positive definite, so the joint angles are flat outputs with
relative degrees (2, 2) (computed torque); the decoupling matrix M(q)^-1 depends on q2. Two
uniform 1 kg, 1 m rods (our values). No disturbance (nd = 0).
"""

from __future__ import annotations

import casadi as ca

from flatmpc.scenario import CostWeights, Scenario
from flatmpc.system import FlatSystem, Parameter, Quantity, Signal


def build() -> FlatSystem:
    """The two-link arm with the joint angles as flat outputs."""
    q1, q2, w1, w2 = (ca.SX.sym(n) for n in ("q1", "q2", "w1", "w2"))
    tau1, tau2 = ca.SX.sym("tau1"), ca.SX.sym("tau2")
    m1, m2, l1, lc1, lc2, I1, I2, g0 = (ca.SX.sym(n) for n in ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "g0"))

    c2, h = ca.cos(q2), m2 * l1 * lc2 * ca.sin(q2)
    M11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + I1 + I2
    M12 = m2 * (lc2**2 + l1 * lc2 * c2) + I2
    M22 = m2 * lc2**2 + I2
    n1 = -h * (2 * w1 * w2 + w2**2) + (m1 * lc1 + m2 * l1) * g0 * ca.cos(q1) + m2 * lc2 * g0 * ca.cos(q1 + q2)
    n2 = h * w1**2 + m2 * lc2 * g0 * ca.cos(q1 + q2)
    det = M11 * M22 - M12**2
    acc1 = (M22 * (tau1 - n1) - M12 * (tau2 - n2)) / det   # [rad/s^2]
    acc2 = (M11 * (tau2 - n2) - M12 * (tau1 - n1)) / det   # [rad/s^2]

    return FlatSystem(
        name="two_link_arm",
        description="planar two-link arm with gravity (Spong-Hutchinson-Vidyasagar), flat outputs q1, q2",
        states=[
            Signal(q1, "rad", "shoulder angle from the horizontal", (-3.0, 3.0)),
            Signal(q2, "rad", "elbow angle relative to link 1", (-3.0, 3.0)),
            Signal(w1, "rad/s", "shoulder angular velocity", (-3.0, 3.0)),
            Signal(w2, "rad/s", "elbow angular velocity", (-3.0, 3.0)),
        ],
        inputs=[
            Signal(tau1, "N m", "shoulder torque", (-50.0, 50.0)),
            Signal(tau2, "N m", "elbow torque", (-20.0, 20.0)),
        ],
        parameters=[
            Parameter(m1, 1.0, "kg", "mass of link 1", positive=True),
            Parameter(m2, 1.0, "kg", "mass of link 2", positive=True),
            Parameter(l1, 1.0, "m", "length of link 1", positive=True),
            Parameter(lc1, 0.5, "m", "joint 1 to centre of mass of link 1", range=(0.0, float("inf"))),
            Parameter(lc2, 0.5, "m", "joint 2 to centre of mass of link 2", range=(0.0, float("inf"))),
            Parameter(I1, 1.0 / 12.0, "kg m^2", "inertia of link 1 about its centre of mass",
                      range=(0.0, float("inf"))),
            Parameter(I2, 1.0 / 12.0, "kg m^2", "inertia of link 2 about its centre of mass",
                      range=(0.0, float("inf"))),
            Parameter(g0, 9.81, "m/s^2", "gravitational acceleration", range=(0.0, float("inf"))),
        ],
        dynamics=[w1, w2, acc1, acc2],
        flat_output=[q1, q2],
        output_names=["shoulder", "elbow"],
        quantities=[
            Quantity("shoulder_angle", q1, "rad", "shoulder angle q1"),
            Quantity("elbow_angle", q2, "rad", "elbow angle q2"),
            Quantity("shoulder_torque", tau1, "N m", "shoulder torque"),
            Quantity("elbow_torque", tau2, "N m", "elbow torque"),
        ],
    )


def scenario() -> Scenario:
    """Regulate both joints to the horizontal stretched pose (q = 0) from q = (0.4, -0.3) rad.

    v = q'' [rad/s^2], bounded by 50 rad/s^2; Bryson weights 0.05 rad and 0.5 rad/s.
    """
    return Scenario(
        cost=CostWeights(
            Q={"q1": 1.0 / 0.05**2, "q2": 1.0 / 0.05**2, "w1": 1.0 / 0.5**2, "w2": 1.0 / 0.5**2},
            R=1.0 / 50.0**2,
        ),
        v_bounds=(-50.0, 50.0),
        Ts=0.01,
        duration=3.0,
        Np=10,
        x0={"q1": 0.4, "q2": -0.3},
        road=None,
        dfff_bandwidth=8.0,
        description="joint regulation to q = 0 against gravity; weights and bounds are ours",
    )
