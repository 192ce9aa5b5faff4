"""Vertical linear-motor stage with a saturating force constant and tanh friction (a test model, SISO).

Natural coordinates: height z [m], speed w [m/s], coil current i [A]; input coil voltage u [V].

    m w' = Kf Isat tanh(i / Isat) - m g - Fc tanh(w / ws) - b w     (saturating force constant)
    L i' = u - R i - Ke w

Flat output the height z (relative degree 3). The state map inverts tanh(i / Isat) (nonlinear),
and the stage is held against gravity by a nonzero current, so the operating point (z ~ 0.1..0.3 m,
i ~ 1 A, u ~ 2 V) is far from the origin.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Quantity, Scenario, Signal
from flatmpc.references import Setpoint

M, G, KF, ISAT, FC, WS, B, R_, L_, KE = 2.0, 9.81, 20.0, 3.0, 3.0, 0.01, 2.0, 2.0, 5e-3, 20.0


def build() -> FlatSystem:
    z, w, i, u = (ca.SX.sym(n) for n in ("z", "w", "i", "u"))
    m, g, Kf, Isat, Fc, ws, b, R, L, Ke = (
        ca.SX.sym(n) for n in ("m", "g", "Kf", "Isat", "Fc", "ws", "b", "R", "L", "Ke"))
    F = Kf * Isat * ca.tanh(i / Isat)
    return FlatSystem(
        name="lift_stage",
        description="vertical linear-motor stage, saturating force constant, tanh Coulomb friction",
        states=[Signal(z, "m", "height", (0.0, 0.4)),
                Signal(w, "m/s", "speed", (-1.0, 1.0)),
                Signal(i, "A", "coil current", (-5.0, 5.0))],
        inputs=[Signal(u, "V", "coil voltage", (-40.0, 40.0), limits=(-6.0, 12.0))],
        parameters=[Parameter(m, M, "kg", "moving mass", positive=True),
                    Parameter(g, G, "m/s^2", "gravity", positive=True),
                    Parameter(Kf, KF, "N/A", "force constant at zero current", positive=True),
                    Parameter(Isat, ISAT, "A", "saturation current", positive=True),
                    Parameter(Fc, FC, "N", "Coulomb friction", positive=True),
                    Parameter(ws, WS, "m/s", "friction regularization speed", positive=True),
                    Parameter(b, B, "N s/m", "viscous friction", positive=True),
                    Parameter(R, R_, "ohm", "coil resistance", positive=True),
                    Parameter(L, L_, "H", "coil inductance", positive=True),
                    Parameter(Ke, KE, "V s/m", "back-emf constant", positive=True)],
        dynamics=[w, (F - m * g - Fc * ca.tanh(w / ws) - b * w) / m, (u - R * i - Ke * w) / L],
        flat_output=[z],
        output_names=["height"],
        quantities=[Quantity("motor_force", F, "N", "motor force"),
                    Quantity("coil_power", R * i**2, "W", "copper loss")],
    )


def _hold_current(zdummy: float = 0.0) -> float:
    import math
    return ISAT * math.atanh(M * G / (KF * ISAT))


def scenario() -> Scenario:
    i0 = _hold_current()
    return Scenario(
        cost=CostWeights(Q={"z": 1e4, "w": 1.0, "i": 1e-2}, R=1e-10),
        Ts=0.005, Np=20, duration=1.0,
        x0={"z": 0.10, "w": 0.0, "i": i0},
        dfff_bandwidth=20.0,
        limits={"u": (-6.0, 12.0), "w": (-0.3, 0.3)},
        soft_penalty=(1e4, 1e6),
        reference=Setpoint({"height": [(0.0, 0.10), (0.05, 0.30)]}),
        description="lift 0.10 -> 0.30 m at t = 0.05 s; voltage -6..12 V (hard), speed +-0.3 m/s (soft)",
    )
