"""Reaction-wheel pendulum with its pivot angular momentum as the flat output (a test model).

The pendulum (angle theta from upright, rate w) carries a wheel spun by a motor torque tau
(wheel speed Omega relative to the pendulum)::

    Jp theta'' = m g l sin(theta) - tau
    Jw (theta'' + Omega') = tau

The angular momentum about the pivot ``h = (Jp + Jw) w + Jw Omega`` obeys ``h' = m g l sin(theta)``:
tau enters h' twice and cancels algebraically, so h has relative degree 3 = nx. The state map
needs ``theta = asin(h' / (m g l))``: unique on |theta| < pi/2, singular at +-pi/2.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal


def build() -> FlatSystem:
    th, w, Om, tau = (ca.SX.sym(n) for n in ("theta", "w", "Omega", "tau"))
    Jp, Jw, m, g, l = (ca.SX.sym(n) for n in ("Jp", "Jw", "m", "g", "l"))
    th_dd = (m * g * l * ca.sin(th) - tau) / Jp
    return FlatSystem(
        name="reaction_wheel",
        description="reaction-wheel pendulum, flat output the pivot angular momentum",
        states=[
            Signal(th, "rad", "pendulum angle from upright", (-0.6, 0.6)),
            Signal(w, "rad/s", "pendulum rate", (-3.0, 3.0)),
            Signal(Om, "rad/s", "wheel speed relative to the pendulum", (-200.0, 200.0)),
        ],
        inputs=[Signal(tau, "N m", "motor torque", (-0.5, 0.5), limits=(-0.25, 0.25))],
        parameters=[
            Parameter(Jp, 6.0e-3, "kg m^2", "pendulum inertia about the pivot"),
            Parameter(Jw, 1.2e-4, "kg m^2", "wheel inertia"),
            Parameter(m, 0.5, "kg", "total mass"),
            Parameter(g, 9.81, "m/s^2", "gravity"),
            Parameter(l, 0.1, "m", "distance pivot - centre of mass"),
        ],
        dynamics=[w, th_dd, tau / Jw - th_dd],
        flat_output=[(Jp + Jw) * w + Jw * Om],
        output_names=["h"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"theta": 100.0, "w": 1.0, "Omega": 1e-4}, R=1.0),
        Ts=0.005, Np=20, duration=2.0,
        x0={"theta": 0.15, "w": 0.0, "Omega": 0.0},
        dfff_bandwidth=8.0,
        limits={"tau": (-0.25, 0.25)},
    )
