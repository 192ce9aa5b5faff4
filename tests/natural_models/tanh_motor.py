"""DC motor with smooth Coulomb friction and a load torque (a test model).

States: shaft angle theta [rad], speed w [rad/s], armature current i [A]; input: voltage u [V];
disturbance: load torque tau_l [N m]::

    J w' = Kt i - b w - Fc tanh(w / w_s) - tau_l
    L i' = u - R i - Ke w

Flat output the shaft angle (named ``angle``; relative degree 3). The flat coordinates depend on w through tanh, so the
state map is nonlinear; it is block-triangular (theta, then w, then i linearly).

``scenarios()["speed_limit"]``: a 4 rad step of the angle at t = 0.05 s with the speed limited to
|w| <= 8 rad/s (soft, exact penalty) and the voltage to +-12 V (hard). Without the speed limit
NMPC-IPOPT (Np = 20) drives the shaft to 45 rad/s; with it, it holds 8 rad/s for 0.4 s of the
move (81 of 200 samples) and ends at 4.06 rad after 1 s.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint


def build() -> FlatSystem:
    th, w, i, u, tl = (ca.SX.sym(n) for n in ("theta", "w", "i", "u", "tau_l"))
    J, b, Fc, ws, Kt, Ke, R, L = (ca.SX.sym(n) for n in ("J", "b", "Fc", "ws", "Kt", "Ke", "R", "L"))
    return FlatSystem(
        name="tanh_motor",
        description="DC motor with tanh Coulomb friction",
        states=[
            Signal(th, "rad", "shaft angle", (-10.0, 10.0)),
            Signal(w, "rad/s", "shaft speed", (-20.0, 20.0)),
            Signal(i, "A", "armature current", (-6.0, 6.0)),
        ],
        inputs=[Signal(u, "V", "armature voltage", (-24.0, 24.0), limits=(-12.0, 12.0))],
        disturbances=[Signal(tl, "N m", "load torque", (-0.05, 0.05))],
        parameters=[
            Parameter(J, 2.0e-4, "kg m^2"), Parameter(b, 1.0e-4, "N m s"), Parameter(Fc, 0.02, "N m"),
            Parameter(ws, 0.05, "rad/s"), Parameter(Kt, 0.05, "N m/A"), Parameter(Ke, 0.05, "V s"),
            Parameter(R, 1.2, "ohm"), Parameter(L, 1.0e-3, "H"),
        ],
        dynamics=[w, (Kt * i - b * w - Fc * ca.tanh(w / ws) - tl) / J, (u - R * i - Ke * w) / L],
        flat_output=[th],
        output_names=["angle"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"theta": 100.0, "w": 0.01, "i": 0.01}, R=1e-8),
        Ts=0.005, Np=20, duration=1.0,
        x0={"theta": 1.0},
        dfff_bandwidth=20.0,
        limits={"u": (-12.0, 12.0)},
    )


def scenarios() -> dict[str, Scenario]:
    return {
        "speed_limit": Scenario(
            cost=CostWeights(Q={"theta": 100.0, "w": 0.01, "i": 0.01}, R=1e-8),
            Ts=0.005, Np=20, duration=1.0,
            x0={},
            dfff_bandwidth=20.0,
            limits={"u": (-12.0, 12.0), "w": (-8.0, 8.0)},
            soft_penalty=(1e6, 1e6),
            reference=Setpoint({"angle": [(0.0, 0.0), (0.05, 4.0)]}),
            description="4 rad angle step; speed within +-8 rad/s (soft), voltage within +-12 V",
        )
    }
