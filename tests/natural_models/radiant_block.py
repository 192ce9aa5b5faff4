"""A block heated by a resistor and losing heat by convection and radiation, held far above ambient.

Natural coordinates: the block temperature T [K] (around 600 K), the heater power P [W] as the
input; C dT/dt = P - h A (T - Ta) - eps sigma A (T^4 - Ta^4). Flat output T (relative degree 1).
``build()`` adds an unknown load on dT/dt (:func:`flatmpc.system.with_disturbances`) for
offset-free control; the scenario's plant has a 10 % larger convection coefficient than the model.
"""

from __future__ import annotations

import casadi as ca

from flatmpc.references import Setpoint
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.sensors import Sensor
from flatmpc.system import FlatSystem, Parameter, Quantity, Signal, with_disturbances

SETPOINT = 600.0
"""The temperature setpoint [K]."""


def build_nominal() -> FlatSystem:
    T, P = ca.SX.sym("T"), ca.SX.sym("P")
    C, h, A, eps, Ta = (ca.SX.sym(n) for n in ("C", "h", "A", "eps", "Ta"))
    sigma = 5.670374419e-8
    return FlatSystem(
        name="radiant_block",
        description="a resistively heated block with convective and radiative losses",
        states=[Signal(T, "K", "block temperature", (300.0, 900.0))],
        inputs=[Signal(P, "W", "heater power", (0.0, 3000.0), limits=(0.0, 3000.0))],
        parameters=[Parameter(C, 900.0, "J/K", "heat capacity", positive=True),
                    Parameter(h, 15.0, "W/(m^2 K)", "convection coefficient", positive=True),
                    Parameter(A, 0.06, "m^2", "surface", positive=True),
                    Parameter(eps, 0.8, "", "emissivity", positive=True),
                    Parameter(Ta, 295.0, "K", "ambient temperature", positive=True)],
        dynamics=[(P - h * A * (T - Ta) - eps * sigma * A * (T**4 - Ta**4)) / C],
        flat_output=[T],
        output_names=["T_out"],
        quantities=[Quantity("temperature", T, "K", "block temperature")],
        sensors=[Sensor("temperature", 1e-3, description="thermocouple")],
    )


def build() -> FlatSystem:
    return with_disturbances(build_nominal(), states={"T": (-2.0, 2.0)})


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"T": 1.0}, R=1.0),
        Ts=1.0,
        duration=300.0,
        Np=20,
        dfff_bandwidth=0.05,
        initial_state="given",
        x0={"T": 595.0},
        reference=Setpoint({"T_out": SETPOINT}),
        plant_parameters={"h": 16.5},
        description="hold 600 K; the plant's convection 10 % above the model's",
    )
