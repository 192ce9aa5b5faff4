"""Systems of our own for the prediction-hold tests (tests/test_prediction_hold.py); none is bundled.

* ``spring_cart``: linear, a mass on a spring and damper pushed by F and by a disturbance force w:
  the u-held prediction must be the plant's exact zero-order hold (a ramp w: the drift too).
* ``base_excited``: a mass on a stiff spring to a moving base w (displacement, like a road) with a
  quadratic damper, so the within-sample feedback changes with the velocity; x has a soft limit and
  F a hard one, and a (1 - cos) bump in w makes both bind. A model file: ``build()``,
  ``scenario()``.
* ``bent_drift``: a nonlinear state map (z2 = x2 + 0.5 x1^2) with a disturbance force, for the drift
  on the general path, its compiled step and the C step.
"""

from __future__ import annotations

import casadi as ca

from flatmpc.roads.bump import Bump
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.system import FlatSystem, Parameter, Quantity, Signal


def spring_cart() -> FlatSystem:
    y, vy, F, w = ca.SX.sym("y"), ca.SX.sym("vy"), ca.SX.sym("F"), ca.SX.sym("w")
    m, k, c = ca.SX.sym("m"), ca.SX.sym("k"), ca.SX.sym("c")
    return FlatSystem(
        name="spring_cart",
        states=[Signal(y, "m", range=(-1, 1)), Signal(vy, "m/s", range=(-5, 5))],
        inputs=[Signal(F, "N", range=(-100, 100))],
        disturbances=[Signal(w, "N", range=(-50, 50))],
        parameters=[Parameter(m, 1.5, "kg"), Parameter(k, 900.0, "N/m"), Parameter(c, 6.0, "N s/m")],
        dynamics=[vy, (F + w - k * y - c * vy) / m],
        flat_output=[y],
        output_names=["Y"],
    )


def build() -> FlatSystem:
    """``base_excited``: m x'' = F - k (x - w) - c1 x' - c2 x' |x'| (a damper to the ground)."""
    x, vx, F, w = ca.SX.sym("x"), ca.SX.sym("vx"), ca.SX.sym("F"), ca.SX.sym("w")
    m, k, c1, c2 = ca.SX.sym("m"), ca.SX.sym("k"), ca.SX.sym("c1"), ca.SX.sym("c2")
    return FlatSystem(
        name="base_excited",
        states=[Signal(x, "m", "mass position", (-0.3, 0.3)), Signal(vx, "m/s", "mass velocity", (-4, 4))],
        inputs=[Signal(F, "N", "actuator force", (-400, 400))],
        disturbances=[Signal(w, "m", "base position", (-0.2, 0.2))],
        parameters=[Parameter(m, 2.0, "kg"), Parameter(k, 4000.0, "N/m"), Parameter(c1, 10.0, "N s/m"),
                    Parameter(c2, 60.0, "N s^2/m^2")],
        dynamics=[vx, (F - k * x + k * w - c1 * vx - c2 * vx * ca.fabs(vx)) / m],
        flat_output=[x],
        output_names=["X"],
        quantities=[Quantity("stroke", x - w, "m", "spring stroke x - w"),
                    Quantity("acceleration", (F - k * x + k * w - c1 * vx - c2 * vx * ca.fabs(vx)) / m, "m/s^2",
                             "mass acceleration")],
    )


def scenario() -> Scenario:
    """A 6 cm base bump at Ts = 5 ms, u held (zoh), |F| <= 150 N (hard), |x| <= 3 cm (soft)."""
    return Scenario(
        cost=CostWeights(Q={"x": 1.0 / 0.02**2}, R=1.0 / 1e6**2, quantities={"acceleration": 1.0 / 20.0**2}),
        Ts=0.005,
        duration=0.6,
        Np=20,
        road=Bump(height=0.06, length=1.0, speed=8.0, start=0.1),
        controller_options={"mpc-df": {"disturbance_model": "preview"}},
        initial_state="flat_origin",
        input_hold="zoh",
        limits={"F": (-150.0, 150.0), "x": (-0.03, 0.03)},
        description="own test system: base bump, actuator 150 N, position 3 cm",
    )


def bent_drift() -> FlatSystem:
    x1, x2, u, w = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u"), ca.SX.sym("w")
    return FlatSystem(
        name="bent_drift",
        states=[Signal(x1, "m", range=(-1.5, 1.5)), Signal(x2, "m/s", range=(-3, 3))],
        inputs=[Signal(u, "N", range=(-30, 30))],
        disturbances=[Signal(w, "N", range=(-5, 5))],
        parameters=[],
        dynamics=[x2 + 0.5 * x1**2, u + w],
        flat_output=[x1],
        output_names=["Y"],
    )
