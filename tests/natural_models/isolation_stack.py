"""Active vibration-isolation stack: three masses, an inertial actuator between the first two.

Masses m1 (actuator plate), m2 (payload), m3 (frame) on a line. The states are those the
sensors give: the actuator's stroke s = x1 - x2, the mount's deflection q = x2 - x3 and the
frame's position x3, with their rates [m, m/s]. The actuator force F and a damper c1 act between m1
and m2 (internal: +F on m1, -F on m2); hardening springs couple m1-m2 (k1), m2-m3 (k2) and m3 to
the ground (k3)::

    f_i(s) = k_i s + kn_i s^3

The momentum-weighted position ``y = m1 (x3 + q + s) + m2 (x3 + q) + m3 x3`` sees only the ground spring
(``y'' = -f3(x3)``): F and the damper cancel in y'' algebraically, and y has relative degree
6 = nx. Its state map is nonlinear (the cubic springs) and block-triangular.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal


def build() -> FlatSystem:
    s, ds, q, dq, x3, v3 = (ca.SX.sym(n) for n in ("s", "ds", "q", "dq", "x3", "v3"))
    F = ca.SX.sym("F")
    m1, m2, m3, c1 = (ca.SX.sym(n) for n in ("m1", "m2", "m3", "c1"))
    k1, k2, k3, kn1, kn2, kn3 = (ca.SX.sym(n) for n in ("k1", "k2", "k3", "kn1", "kn2", "kn3"))

    def spring(k, kn, q):
        return k * q + kn * q**3

    f1 = spring(k1, kn1, s) + c1 * ds
    f2 = spring(k2, kn2, q)
    f3 = spring(k3, kn3, x3)
    a1 = (F - f1) / m1           # actuator plate acceleration [m/s^2]
    a2 = (f1 - F - f2) / m2      # payload acceleration [m/s^2]
    a3 = (f2 - f3) / m3          # frame acceleration [m/s^2]
    return FlatSystem(
        name="isolation_stack",
        description="three-mass isolation stack with an inertial actuator",
        states=[
            Signal(s, "m", "actuator stroke x1 - x2", (-0.02, 0.02)),
            Signal(ds, "m/s", "actuator stroke rate", (-0.5, 0.5)),
            Signal(q, "m", "mount deflection x2 - x3", (-0.02, 0.02)),
            Signal(dq, "m/s", "mount deflection rate", (-0.5, 0.5)),
            Signal(x3, "m", "frame position", (-0.02, 0.02)),
            Signal(v3, "m/s", "frame velocity", (-0.5, 0.5)),
        ],
        inputs=[Signal(F, "N", "actuator force", (-200.0, 200.0), limits=(-60.0, 60.0))],
        parameters=[
            Parameter(m1, 1.5, "kg"), Parameter(m2, 8.0, "kg"), Parameter(m3, 25.0, "kg"),
            Parameter(c1, 30.0, "N s/m"),
            Parameter(k1, 4.0e4, "N/m"), Parameter(k2, 2.0e4, "N/m"), Parameter(k3, 8.0e4, "N/m"),
            Parameter(kn1, 4.0e7, "N/m^3"), Parameter(kn2, 2.0e7, "N/m^3"), Parameter(kn3, 8.0e7, "N/m^3"),
        ],
        dynamics=[ds, a1 - a2, dq, a2 - a3, v3, a3],
        flat_output=[m1 * (x3 + q + s) + m2 * (x3 + q) + m3 * x3],
        output_names=["y"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"s": 1e4, "q": 1e6, "x3": 1e4, "ds": 1.0, "dq": 10.0, "v3": 1.0}, R=1e-4),
        Ts=0.002, Np=20, duration=0.4,
        x0={"q": 0.006, "x3": -0.002},
        dfff_bandwidth=150.0,
        limits={"F": (-60.0, 60.0)},
    )
