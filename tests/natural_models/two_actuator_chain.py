"""Three masses with an internal and an external actuator: a MIMO system in physical coordinates.

m1 sits on a hardening ground spring k0; the actuator Fa and a damper c1 act between m1 and m2
(internal); a hardening spring k2 couples m2 and m3; Fb pushes m3 against a ground damper c3::

    m1 x1'' = -f0(x1) + c1 s' - Fa
    m2 x2'' = -f2(x2 - x3) - c1 s' + Fa
    m3 x3'' =  f2(x2 - x3) - c3 v3 + Fb

with the internal actuator's stroke s = x2 - x1 as a state (what its sensor measures) instead of x2.
Flat outputs as a designer states them: the first pair's momentum-weighted position
``y1 = m1 x1 + m2 (x1 + s)`` (Fa and the damper cancel in y1'' algebraically; relative degree 4) and the
third mass's position ``y2 = x3`` (relative degree 2): 4 + 2 = 6 = nx.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal


def build() -> FlatSystem:
    x1, v1, s, ds, x3, v3 = (ca.SX.sym(n) for n in ("x1", "v1", "s", "ds", "x3", "v3"))
    Fa, Fb = ca.SX.sym("Fa"), ca.SX.sym("Fb")
    m1, m2, m3, c1, c3, k0, kn0, k2, kn2 = (
        ca.SX.sym(n) for n in ("m1", "m2", "m3", "c1", "c3", "k0", "kn0", "k2", "kn2")
    )
    x2 = x1 + s
    f0 = k0 * x1 + kn0 * x1**3
    f2 = k2 * (x2 - x3) + kn2 * (x2 - x3) ** 3
    a1 = (-f0 + c1 * ds - Fa) / m1           # mass 1 acceleration [m/s^2]
    a2 = (-f2 - c1 * ds + Fa) / m2           # mass 2 acceleration [m/s^2]
    return FlatSystem(
        name="two_actuator_chain",
        description="three masses, internal actuator Fa (m1-m2) and external actuator Fb (m3)",
        states=[
            Signal(x1, "m", "mass 1 position", (-0.05, 0.05)),
            Signal(v1, "m/s", "mass 1 velocity", (-1.0, 1.0)),
            Signal(s, "m", "internal actuator stroke x2 - x1", (-0.05, 0.05)),
            Signal(ds, "m/s", "internal actuator stroke rate", (-1.0, 1.0)),
            Signal(x3, "m", "mass 3 position", (-0.05, 0.05)),
            Signal(v3, "m/s", "mass 3 velocity", (-1.0, 1.0)),
        ],
        inputs=[
            Signal(Fa, "N", "internal actuator force", (-300.0, 300.0), limits=(-150.0, 150.0)),
            Signal(Fb, "N", "external actuator force", (-300.0, 300.0), limits=(-150.0, 150.0)),
        ],
        parameters=[
            Parameter(m1, 2.0, "kg"), Parameter(m2, 6.0, "kg"), Parameter(m3, 4.0, "kg"),
            Parameter(c1, 20.0, "N s/m"), Parameter(c3, 40.0, "N s/m"),
            Parameter(k0, 1.0e4, "N/m"), Parameter(kn0, 2.0e6, "N/m^3"),
            Parameter(k2, 3.0e3, "N/m"), Parameter(kn2, 3.0e5, "N/m^3"),
        ],
        dynamics=[v1, a1, ds, a2 - a1, v3, (f2 - c3 * v3 + Fb) / m3],
        flat_output=[m1 * x1 + m2 * (x1 + s), x3],
        output_names=["y1", "y2"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"x1": 1e4, "s": 1e4, "x3": 1e4, "v1": 10.0, "ds": 10.0, "v3": 10.0}, R=1e-4),
        Ts=0.005, Np=20, duration=1.0,
        x0={"x1": 0.01, "s": -0.02, "x3": 0.02},
        dfff_bandwidth=40.0,
        limits={"Fa": (-150.0, 150.0), "Fb": (-150.0, 150.0)},
    )
