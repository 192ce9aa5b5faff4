"""A diode-like heater element bonded to a plate (a test model): P = V Is (exp(V / V0) - 1) [W] heats the
element Te [K], which heats the plate Tp [K], which loses heat to the ambient Ta [K] (an affine state map:
the ambient in kelvin). The drive voltage V [V] is limited to [0, 24] V; dP/dV = 0 at V = 0, so the
decoupling is singular there (the input map is a Newton solve in V). Flat output the plate temperature."""
import casadi as ca

from flatmpc import FlatSystem, Parameter, Signal


def build() -> FlatSystem:
    Te, Tp, V = (ca.SX.sym(n) for n in ("Te", "Tp", "V"))
    Ce, Cp, G, Ga, Ta, Is, V0 = (ca.SX.sym(n) for n in ("Ce", "Cp", "G", "Ga", "Ta", "Is", "V0"))
    P = V * Is * (ca.exp(V / V0) - 1)
    return FlatSystem(
        name="diode_plate",
        states=[Signal(Te, "K", "element", (300.0, 500.0)), Signal(Tp, "K", "plate", (300.0, 420.0))],
        inputs=[Signal(V, "V", "drive voltage", (0.0, 26.0), limits=(0.0, 24.0))],
        parameters=[Parameter(Ce, 50.0, "J/K", positive=True), Parameter(Cp, 2000.0, "J/K", positive=True),
                    Parameter(G, 5.0, "W/K", positive=True), Parameter(Ga, 1.8, "W/K", positive=True),
                    Parameter(Ta, 295.0, "K", positive=True), Parameter(Is, 0.436, "A", positive=True),
                    Parameter(V0, 8.0, "V", positive=True)],
        dynamics=[(P - G * (Te - Tp)) / Ce, (G * (Te - Tp) - Ga * (Tp - Ta)) / Cp],
        flat_output=[Tp], output_names=["plate"])
