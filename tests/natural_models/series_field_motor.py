"""A series-wound DC motor driving a fan-like load (tanh Coulomb friction, exponential drag): a test model.

States: speed w [rad/s], current i [A]; input terminal voltage u [V] (0..24).

    L i' = u - R i - Kf i w            (series field: back-emf Kf i w)
    J w' = Kf i^2 - b w - Fc tanh(w/ws) - c0 (exp(w/w0) - 1)

Flat output w (relative degree 2). State map i = sqrt((J w' + b w + Fc tanh + load) / Kf).
Decoupling d w''/du = 2 Kf i / (J L): zero at i = 0 (a series motor at standstill).
"""
import math

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint

J_, Kf_, R_, L_, b_, Fc_, ws_, c0_, w0_ = 0.01, 0.02, 0.5, 0.01, 1e-3, 0.1, 0.5, 0.05, 50.0
UMAX = 24.0


def build() -> FlatSystem:
    w, i, u = ca.SX.sym("w"), ca.SX.sym("i"), ca.SX.sym("u")
    J, Kf, R, L, b, Fc, ws, c0, w0 = (ca.SX.sym(n) for n in ("J", "Kf", "R", "L", "b", "Fc", "ws", "c0", "w0"))
    load = b * w + Fc * ca.tanh(w / ws) + c0 * (ca.exp(w / w0) - 1)
    return FlatSystem(
        name="series_field_motor",
        description="series-wound DC motor, fan load",
        states=[Signal(w, "rad/s", "speed", (0.0, 200.0)),
                Signal(i, "A", "current", (0.0, 15.0))],
        inputs=[Signal(u, "V", "terminal voltage", (0.0, 48.0), limits=(0.0, UMAX))],
        parameters=[Parameter(J, J_, "kg m^2"), Parameter(Kf, Kf_, "H"), Parameter(R, R_, "ohm"),
                    Parameter(L, L_, "H"), Parameter(b, b_, "N m s"), Parameter(Fc, Fc_, "N m"),
                    Parameter(ws, ws_, "rad/s"), Parameter(c0, c0_, "N m"), Parameter(w0, w0_, "rad/s")],
        dynamics=[(Kf * i**2 - load) / J, (u - R * i - Kf * i * w) / L],
        flat_output=[w],
        output_names=["speed"],
    )


def rest(w: float) -> dict:
    load = b_ * w + Fc_ * math.tanh(w / ws_) + c0_ * (math.exp(w / w0_) - 1)
    return {"w": w, "i": math.sqrt(load / Kf_)}


COST = CostWeights(Q={"w": 1.0, "i": 0.0}, R=1.0 / 1000.0**2)


def scenario() -> Scenario:
    return Scenario(
        cost=COST, Ts=0.01, Np=10, duration=3.0, x0=rest(100.0), dfff_bandwidth=5.0,
        limits={"u": (0.0, UMAX)},
        reference=Setpoint({"speed": [(0.0, 100.0), (0.1, 130.0), (1.5, 60.0)]}),
        description="speed 100 -> 130 -> 60 rad/s; 0..24 V binds accelerating and braking",
    )


def scenarios() -> dict:
    return {
        "cold_start": Scenario(
            cost=COST, Ts=0.01, Np=10, duration=2.0, x0={"w": 0.0, "i": 0.0}, dfff_bandwidth=5.0,
            limits={"u": (0.0, UMAX)},
            reference=Setpoint({"speed": 100.0}),
            description="start from standstill (i = 0: singular decoupling) to 100 rad/s",
        )
    }
