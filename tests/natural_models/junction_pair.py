"""Two cross-coupled junctions (a test model): node voltages V1, V2 [V] on capacitors C, charged by the input
currents I1, I2 [A] and discharged through R; the flat outputs are the collector currents
y1 = Is exp(V1 / VT) + gm V2 and its mirror [A], over five decades across the box. dy/dV is diagonally
dominant on the whole box (Is exp(V / VT) / VT >= 1.4e-5 A/V against gm = 1e-6 S): a true flat output, its
state map a diffeomorphism there. Torn for V2 through the weak coupling gm, the remaining equation in V1
would be steeper than double precision resolves (dV2/dV1 up to -4e7)."""
import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint


def build() -> FlatSystem:
    V1, V2, I1, I2 = (ca.SX.sym(n) for n in ("V1", "V2", "I1", "I2"))
    C, R, Is, VT, gm = (ca.SX.sym(n) for n in ("C", "R", "Is", "VT", "gm"))
    return FlatSystem(
        name="junction_pair",
        states=[Signal(V1, "V", "node 1", (0.45, 0.70)), Signal(V2, "V", "node 2", (0.45, 0.70))],
        inputs=[Signal(I1, "A", "drive 1", (0.0, 1e-3), limits=(0.0, 1e-3)),
                Signal(I2, "A", "drive 2", (0.0, 1e-3), limits=(0.0, 1e-3))],
        parameters=[Parameter(C, 1e-9, "F", positive=True), Parameter(R, 1e3, "Ohm", positive=True),
                    Parameter(Is, 1e-14, "A", positive=True), Parameter(VT, 0.02585, "V", positive=True),
                    Parameter(gm, 1e-6, "S", positive=True)],
        dynamics=[(I1 - V1 / R) / C, (I2 - V2 / R) / C],
        flat_output=[Is * ca.exp(V1 / VT) + gm * V2, Is * ca.exp(V2 / VT) + gm * V1],
        output_names=["y1", "y2"])


def scenario() -> Scenario:
    """From 0.5 V / 0.55 V to collector currents of 0.2 mA and 1 mA (V near 0.57 V and 0.61 V), the drives
    limited to [0, 1] mA (the settled drives are about 0.6 mA: V / R); Ts = 0.1 us against RC = 1 us."""
    return Scenario(cost=CostWeights(Q={"V1": 1.0 / 0.001**2, "V2": 1.0 / 0.001**2}, R=[1e-6, 1e-6]), Ts=1e-7,
                    Np=10, duration=1e-5, x0={"V1": 0.50, "V2": 0.55}, road="zero",
                    reference=Setpoint({"y1": 2e-4, "y2": 1e-3}))
