"""A tank fed through an inline heater (a test model): pump flow F [kg/s], a first-order lag of the pump command
up [V]; tank temperature T [K], heated by the inflow at the heater outlet temperature Th [K]::

    tau F' = -F + Kp up
    M cp T' = F cp (Th - T) - UA (T - Ta)

Flat outputs F and T. The decoupling is proportional to F: pump off (F = 0) is a singular point, and the
scenario starts there, at ambient (Th = T = Ta, the heater outlet's lower limit); setpoint 0.3 kg/s, 333.15 K.
"""
import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint

TA = 293.15


def build():
    F, T, up, Th = (ca.SX.sym(n) for n in ("F", "T", "up", "Th"))
    tau, Kp, M, cp, UA, Ta = (ca.SX.sym(n) for n in ("tau", "Kp", "M", "cp", "UA", "Ta"))
    return FlatSystem(
        name="flow_heater",
        states=[Signal(F, "kg/s", "pump flow", (0.0, 0.6)),
                Signal(T, "K", "tank temperature", (280.0, 370.0), limits=(0.0, 355.0))],
        inputs=[Signal(up, "V", "pump command", (0.0, 12.0), limits=(0.0, 10.0)),
                Signal(Th, "K", "heater outlet temperature", (280.0, 380.0), limits=(TA, 368.0))],
        parameters=[Parameter(tau, 3.0, "s", positive=True), Parameter(Kp, 0.05, "kg/(s V)", positive=True),
                    Parameter(M, 200.0, "kg", positive=True), Parameter(cp, 4.18, "kJ/(kg K)", positive=True),
                    Parameter(UA, 0.05, "kW/K", positive=True), Parameter(Ta, TA, "K")],
        dynamics=[(-F + Kp * up) / tau, (F * cp * (Th - T) - UA * (T - Ta)) / (M * cp)],
        flat_output=[F, T],
        output_names=["flow", "temp"],
    )


def scenario():
    return Scenario(
        cost=CostWeights(Q={"F": 1.0 / 0.01**2, "T": 1.0 / 0.5**2}, R=[1.0 / 0.05**2, 1.0 / 0.05**2]),
        Ts=1.0, Np=20, duration=600.0, x0={"F": 0.0, "T": TA}, road="zero",
        reference=Setpoint({"flow": 0.3, "temp": 333.15}),
    )
