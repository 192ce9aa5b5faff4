"""A flat system of our own for estimation and offset-free control (notebook 06 and
tests/test_estimation_offset_free.py; not a bundled model).

``positioner``: a stage of mass m on a hardening spring with viscous friction, driven through an
actuator lag, with an unknown constant load on the stage (an acceleration [m/s^2]) as a disturbance channel
(:func:`flatmpc.system.with_disturbances`, so the flatness maps carry it in dbar)::

    q' = w                                          (position [m])
    w' = (F - k q - k3 q^3 - c w) / m + w_load      (velocity [m/s])
    F' = (u - F) / tau                              (actuator force [N])

Flat output y = q (relative degree 3); sensors: the position (an encoder) and the actuator's force.
``scenario()`` holds q at 0.1 m from rest; ``plant_parameters`` gives the plant a 10 % stiffer
spring than the controllers' model (k), so a controller that trusts the model ends off the setpoint
and one whose estimator estimates the offset (``DisturbanceModel("constant")``) does not.
"""

from __future__ import annotations

import casadi as ca

from flatmpc.estimation import DisturbanceModel, EstimatorOptions
from flatmpc.references import Setpoint
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.sensors import Sensor
from flatmpc.system import FlatSystem, Parameter, Quantity, Signal, with_disturbances

__all__ = ["SETPOINT", "build", "build_nominal", "estimator_options", "scenario"]

SETPOINT = 0.1
"""The position setpoint [m]."""


def build_nominal() -> FlatSystem:
    """The positioner without the offset channel."""
    q, w, F, u = (ca.SX.sym(n) for n in ("q", "w", "F", "u"))
    m, k, k3, c, tau = (ca.SX.sym(n) for n in ("m", "k", "k3", "c", "tau"))
    return FlatSystem(
        name="positioner",
        description="mass on a hardening spring through an actuator lag (estimation test system)",
        states=[Signal(q, "m", "position", (-0.3, 0.3)), Signal(w, "m/s", "velocity", (-1.0, 1.0)),
                Signal(F, "N", "actuator force", (-40.0, 40.0))],
        inputs=[Signal(u, "N", "force command", (-40.0, 40.0))],
        parameters=[
            Parameter(m, 2.0, "kg", "moving mass", positive=True),
            Parameter(k, 100.0, "N/m", "spring stiffness", positive=True),
            Parameter(k3, 500.0, "N/m^3", "cubic stiffness", range=(0.0, float("inf"))),
            Parameter(c, 4.0, "N s/m", "viscous friction", range=(0.0, float("inf"))),
            Parameter(tau, 0.02, "s", "actuator lag", positive=True),
        ],
        dynamics=[w, (F - k * q - k3 * q**3 - c * w) / m, (u - F) / tau],
        flat_output=[q],
        output_names=["y"],
        quantities=[Quantity("position", q, "m", "stage position"), Quantity("force", F, "N", "actuator force")],
        sensors=[Sensor("position", 1e-6, description="linear encoder"),
                 Sensor("force", 1e-3, description="load cell")],
    )


def build() -> FlatSystem:
    """The positioner with an unknown load ``w_load`` [m/s^2] on the stage as a disturbance."""
    return with_disturbances(build_nominal(), states={"w": (-5.0, 5.0)})


def estimator_options(kind: str = "ekf") -> EstimatorOptions:
    """The load as a constant (random walk) of the estimator."""
    return EstimatorOptions(kind=kind, disturbances={"w_load": DisturbanceModel("constant", intensity=1.0)})  # type: ignore[arg-type]


def scenario() -> Scenario:
    """Hold q = 0.1 m from rest for 6 s at Ts = 10 ms; the plant's spring 10 % stiffer than the model's."""
    return Scenario(
        cost=CostWeights(Q={"q": 1.0 / 0.01**2, "w": 1.0 / 0.1**2, "F": 1.0 / 10.0**2}, R=1.0 / 1e4**2),
        Ts=0.01,
        duration=6.0,
        Np=20,
        dfff_bandwidth=8.0,
        reference=Setpoint({"y": SETPOINT}),
        plant_parameters={"k": 110.0},
        description="position setpoint 0.1 m, plant spring +10 %",
    )
