"""A sprung mass positioned by a lagging voice-coil actuator whose force constant falls off along the stroke.

Natural coordinates: position y [m], speed w [m/s], actuator force F [N]; input the coil voltage u [V];
a previewed disturbance force d [N] on the mass::

    m w' = F - k y - c w + d,      tau F' = g(y) u - F,      g(y) = g0 / (1 + (y / L)^2)

Flat output y (relative degree 3): the state map (y, w, (F - k y - c w + d) / m) is linear in x and d,
the input map u = (tau F' + F) / g(y) is not, so the within-sample feedback of the u-held prediction
varies with the stroke and the voltage, and MPC-DF re-discretizes its hold along the plan. Weighted
quantities: the actuator force (linear in the flat coordinates and d) and the spring force with its
preload k (y + y_pre) (an offset). ``scenario()``: back from 3 cm to the origin while a 60 N (1 - cos)
force pulse passes, the voltage limited to +-5 V (hard, binding) and the speed to +-0.25 m/s (soft).
``build(disturbed=False)``, ``scenario(disturbed=False)``: the same without the disturbance (no dbar).
"""

from __future__ import annotations

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.roads.bump import Bump
from flatmpc.system import Quantity


def build(disturbed: bool = True) -> FlatSystem:
    y, w, F, u = (ca.SX.sym(n) for n in ("y", "w", "F", "u"))
    d = ca.SX.sym("d") if disturbed else 0.0
    m, k, c, tau, g0, L, y_pre = (ca.SX.sym(n) for n in ("m", "k", "c", "tau", "g0", "L", "y_pre"))
    g = g0 / (1 + (y / L) ** 2)
    return FlatSystem(
        name="stroke_actuator",
        description="sprung mass on a lagging voice coil whose force constant falls along the stroke",
        states=[Signal(y, "m", "position", (-0.1, 0.1)), Signal(w, "m/s", "speed", (-1.0, 1.0)),
                Signal(F, "N", "actuator force", (-150.0, 150.0))],
        inputs=[Signal(u, "V", "coil voltage", (-40.0, 40.0), limits=(-5.0, 5.0))],
        disturbances=[Signal(d, "N", "disturbance force", (-100.0, 100.0))] if disturbed else [],
        parameters=[Parameter(m, 2.0, "kg", "mass", positive=True),
                    Parameter(k, 200.0, "N/m", "spring stiffness", positive=True),
                    Parameter(c, 4.0, "N s/m", "damping", positive=True),
                    Parameter(tau, 0.02, "s", "actuator lag", positive=True),
                    Parameter(g0, 10.0, "N/V", "force constant at mid-stroke", positive=True),
                    Parameter(L, 0.05, "m", "stroke scale of the force constant", positive=True),
                    Parameter(y_pre, 0.01, "m", "spring preload", positive=True)],
        dynamics=[w, (F - k * y - c * w + d) / m, (g * u - F) / tau],
        flat_output=[y],
        output_names=["position"],
        quantities=[Quantity("actuator_force", F, "N", "actuator force F"),
                    Quantity("spring_force", k * (y + y_pre), "N", "spring force with its preload")],
    )


def scenario(disturbed: bool = True) -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"y": 1e4, "w": 1.0}, R=1e-6,
                         quantities={"actuator_force": 1e-3, "spring_force": 1e-3}),
        Ts=0.005, Np=20, duration=1.0,
        x0={"y": 0.03},
        road=Bump(height=60.0, length=0.2, speed=1.0, start=0.35) if disturbed else None,
        dfff_bandwidth=20.0,
        controller_options={"mpc-df": {"disturbance_model": "preview", "solver": "daqp"}},
        input_hold="zoh",
        limits={"u": (-5.0, 5.0), "w": (-0.25, 0.25)},
        soft_penalty=(1e4, 1e4),
        description="back to the origin through a force pulse; voltage +-5 V (hard), speed +-0.25 m/s (soft)",
    )
