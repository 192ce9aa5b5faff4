"""Two carts coupled by a spring, each pushed by a lagging actuator, with tanh Coulomb friction (MIMO, nonlinear map).

Natural coordinates: positions p1, p2 [m], speeds w1, w2 [m/s], actuator forces F1, F2 [N]; inputs the force
commands u1, u2 [N]::

    m1 w1' = F1 - k (p1 - p2) - Fc tanh(w1 / ws) - m1 g sin(a)
    m2 w2' = F2 - k (p2 - p1) - Fc tanh(w2 / ws) - m2 g sin(a)
    tau F1' = u1 - F1,   tau F2' = u2 - F2

Flat outputs p1, p2 (relative degree 3 each); w' carries tanh(w / ws), so the state map is nonlinear.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal


def build() -> FlatSystem:
    p1, w1, F1, p2, w2, F2, u1, u2 = (ca.SX.sym(n) for n in ("p1", "w1", "F1", "p2", "w2", "F2", "u1", "u2"))
    m1, m2, k, Fc, ws, tau, g, a = (ca.SX.sym(n) for n in ("m1", "m2", "k", "Fc", "ws", "tau", "g", "a"))
    return FlatSystem(
        name="lagged_carts",
        description="two spring-coupled carts on an incline, lagging actuators, tanh friction",
        states=[Signal(p1, "m", "cart 1 position", (-1.0, 1.0)), Signal(w1, "m/s", "cart 1 speed", (-2.0, 2.0)),
                Signal(F1, "N", "actuator 1 force", (-150.0, 150.0)),
                Signal(p2, "m", "cart 2 position", (-1.0, 1.0)), Signal(w2, "m/s", "cart 2 speed", (-2.0, 2.0)),
                Signal(F2, "N", "actuator 2 force", (-150.0, 150.0))],
        inputs=[Signal(u1, "N", "force command 1", (-200.0, 200.0), limits=(0.0, 70.0)),
                Signal(u2, "N", "force command 2", (-200.0, 200.0), limits=(0.0, 80.0))],
        parameters=[Parameter(m1, 10.0, "kg", positive=True), Parameter(m2, 15.0, "kg", positive=True),
                    Parameter(k, 100.0, "N/m", positive=True), Parameter(Fc, 8.0, "N", positive=True),
                    Parameter(ws, 0.05, "m/s", positive=True), Parameter(tau, 0.03, "s", positive=True),
                    Parameter(g, 9.81, "m/s^2", positive=True), Parameter(a, 0.349, "rad", positive=True)],
        dynamics=[w1, (F1 - k * (p1 - p2) - Fc * ca.tanh(w1 / ws) - m1 * g * ca.sin(a)) / m1, (u1 - F1) / tau,
                  w2, (F2 - k * (p2 - p1) - Fc * ca.tanh(w2 / ws) - m2 * g * ca.sin(a)) / m2, (u2 - F2) / tau],
        flat_output=[p1, p2],
        output_names=["pos1", "pos2"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"p1": 1e3, "w1": 1.0, "F1": 1e-4, "p2": 1e3, "w2": 1.0, "F2": 1e-4}, R=1e-8),
        Ts=0.01, Np=10, duration=2.0,
        x0={"p1": 0.5, "w1": 0.0, "F1": 33.55, "p2": -0.4, "w2": 0.0, "F2": 50.3},
        dfff_bandwidth=5.0,
        limits={"u1": (0.0, 70.0), "u2": (0.0, 80.0), "w1": (-0.5, 0.5)},
        soft_penalty=(1e5, 1e5),
        description="both carts back to 0 on the slope; forces 0..70 / 0..80 N (hard), cart 1 speed +-0.5 m/s (soft)",
    )
