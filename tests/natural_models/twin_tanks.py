"""Two pumped header tanks feeding two process tanks connected by a pipe (MIMO, 2 pumps): a test model.

A new user's trial model, unchanged. Its inverse state map has roots on the box's edges (h1 = 0.02,
the low end of its range), where the residual rounds to either sign: tests/test_flatness_box_edge.py.

States h1, h2 (headers), h3, h4 (process tanks) [m]; inputs Q1, Q2 [L/s] (0..0.8 each).

    Au h1' = 1e-3 Q1 - au sqrt(2 g h1)
    Au h2' = 1e-3 Q2 - au sqrt(2 g h2)
    Al h3' = au sqrt(2 g h1) - al sqrt(2 g h3) - c (h3 - h4)
    Al h4' = au sqrt(2 g h2) - al sqrt(2 g h4) + c (h3 - h4)

Flat outputs h3, h4 (relative degrees 2, 2).
"""
import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint

Au_, au_, Al_, al_, c_, g_ = 0.03, 1.5e-4, 0.06, 1.6e-4, 1.0e-3, 9.81
QMAX = 0.8


def build() -> FlatSystem:
    h1, h2, h3, h4 = (ca.SX.sym(n) for n in ("h1", "h2", "h3", "h4"))
    Q1, Q2 = ca.SX.sym("Q1"), ca.SX.sym("Q2")
    Au, au, Al, al, c, g = (ca.SX.sym(n) for n in ("Au", "au", "Al", "al", "c", "g"))
    o = lambda a, h: a * ca.sqrt(2 * g * h)  # noqa: E731
    return FlatSystem(
        name="twin_tanks",
        description="two pumped header tanks over two coupled process tanks",
        states=[Signal(h1, "m", "header 1 level", (0.02, 1.5)), Signal(h2, "m", "header 2 level", (0.02, 1.5)),
                Signal(h3, "m", "process tank 3 level", (0.05, 1.0)),
                Signal(h4, "m", "process tank 4 level", (0.05, 1.0))],
        inputs=[Signal(Q1, "L/s", "pump 1 flow", (0.0, 1.6), limits=(0.0, QMAX)),
                Signal(Q2, "L/s", "pump 2 flow", (0.0, 1.6), limits=(0.0, QMAX))],
        parameters=[Parameter(Au, Au_, "m^2", positive=True), Parameter(au, au_, "m^2", positive=True),
                    Parameter(Al, Al_, "m^2", positive=True), Parameter(al, al_, "m^2", positive=True),
                    Parameter(c, c_, "m^2/s", positive=True), Parameter(g, g_, "m/s^2", positive=True)],
        dynamics=[(1e-3 * Q1 - o(au, h1)) / Au, (1e-3 * Q2 - o(au, h2)) / Au,
                  (o(au, h1) - o(al, h3) - c * (h3 - h4)) / Al, (o(au, h2) - o(al, h4) + c * (h3 - h4)) / Al],
        flat_output=[h3, h4],
        output_names=["L3", "L4"],
    )


def rest(h3: float, h4: float) -> dict:
    g2 = 2 * g_
    q3 = al_ * (g2 * h3) ** 0.5 + c_ * (h3 - h4)
    q4 = al_ * (g2 * h4) ** 0.5 - c_ * (h3 - h4)
    return {"h1": (q3 / au_) ** 2 / g2, "h2": (q4 / au_) ** 2 / g2, "h3": h3, "h4": h4}


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"h1": 1e2, "h2": 1e2, "h3": 1e4, "h4": 1e4}, R=1e8),
        Ts=2.0, Np=10, duration=400.0, x0=rest(0.5, 0.3), dfff_bandwidth=0.02,
        limits={"Q1": (0.0, QMAX), "Q2": (0.0, QMAX)},
        reference=Setpoint({"L3": [(0.0, 0.5), (10.0, 0.4)], "L4": [(0.0, 0.3), (10.0, 0.5)]}),
        description="swap: tank 3 0.5 -> 0.4 m, tank 4 0.3 -> 0.5 m; pump 1 to 0, pump 2 to its 0.8 L/s max",
    )
