"""Reaction-wheel pendulum driven by a DC motor: voltage in, the pivot momentum as flat output.

As ``reaction_wheel.py`` with the motor's electrical dynamics: the torque is ``Kt i`` with the
armature current i a state, ``L i' = u - R i - Ke Omega`` (Omega the wheel speed relative to the
pendulum, which the back-EMF sees). The pivot angular momentum ``h = (Jp + Jw) w + Jw Omega``
has ``h' = m g l sin(theta)``: the motor torque (the current) cancels in h' algebraically, so u
first appears in h'''' and h has relative degree 4 = nx.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal


def build() -> FlatSystem:
    th, w, Om, i, u = (ca.SX.sym(n) for n in ("theta", "w", "Omega", "i", "u"))
    Jp, Jw, m, g, l, Kt, Ke, R, L = (ca.SX.sym(n) for n in ("Jp", "Jw", "m", "g", "l", "Kt", "Ke", "R", "L"))
    tau = Kt * i
    th_dd = (m * g * l * ca.sin(th) - tau) / Jp
    return FlatSystem(
        name="wheel_motor",
        description="reaction-wheel pendulum with a DC motor, flat output the pivot angular momentum",
        states=[
            Signal(th, "rad", "pendulum angle from upright", (-0.6, 0.6)),
            Signal(w, "rad/s", "pendulum rate", (-3.0, 3.0)),
            Signal(Om, "rad/s", "wheel speed relative to the pendulum", (-200.0, 200.0)),
            Signal(i, "A", "armature current", (-5.0, 5.0)),
        ],
        inputs=[Signal(u, "V", "armature voltage", (-24.0, 24.0), limits=(-12.0, 12.0))],
        parameters=[
            Parameter(Jp, 6.0e-3, "kg m^2", "pendulum inertia about the pivot"),
            Parameter(Jw, 1.2e-4, "kg m^2", "wheel inertia"),
            Parameter(m, 0.5, "kg", "total mass"),
            Parameter(g, 9.81, "m/s^2", "gravity"),
            Parameter(l, 0.1, "m", "distance pivot - centre of mass"),
            Parameter(Kt, 0.05, "N m/A", "torque constant"),
            Parameter(Ke, 0.05, "V s", "back-EMF constant"),
            Parameter(R, 1.5, "ohm", "armature resistance"),
            Parameter(L, 2.0e-3, "H", "armature inductance"),
        ],
        dynamics=[w, th_dd, tau / Jw - th_dd, (u - R * i - Ke * Om) / L],
        flat_output=[(Jp + Jw) * w + Jw * Om],
        output_names=["h"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"theta": 100.0, "w": 1.0, "Omega": 1e-4, "i": 1e-2}, R=1e-3),
        Ts=0.005, Np=20, duration=2.0,
        x0={"theta": 0.15},
        dfff_bandwidth=8.0,
        limits={"u": (-12.0, 12.0)},
    )
