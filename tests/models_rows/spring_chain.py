"""Two masses in a chain, the first pushed by a limited force (a linear plant: a test model of the C step with rows
for a constant within-sample feedback).

States: positions x1, x2 [m], speeds v1, v2 [m/s]; input: the force F [N] on mass 1; disturbance: a force w [N]
on mass 2 (previewed)::

    m1 v1' = F - k1 x1 - k (x1 - x2) - c1 v1
    m2 v2' = k (x1 - x2) - c2 v2 + w

Flat output x2 (relative degree 4): x1 = x2 + (m2 x2'' + c2 x2' - w) / k, so the state map is linear (with the
disturbance and its derivatives in it) and the input map affine: the within-sample feedback is constant.
``scenario()``: from rest to x2 = 0.2 m while a (1 - cos) push of 4 N on mass 2 passes; F limited to +-6 N
(hard, binding), the spring's travel x1 - x2 to +-0.02 m (soft).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint
from flatmpc.roads.bump import Bump
from flatmpc.system import Quantity


def build() -> FlatSystem:
    x1, v1, x2, v2, F, w = (ca.SX.sym(n) for n in ("x1", "v1", "x2", "v2", "F", "w"))
    m1, m2, k1, k, c1, c2 = (ca.SX.sym(n) for n in ("m1", "m2", "k1", "k", "c1", "c2"))
    return FlatSystem(
        name="spring_chain",
        description="two masses in a chain, a limited force on the first",
        states=[Signal(x1, "m", "mass 1 position", (-0.5, 0.5)), Signal(v1, "m/s", "mass 1 speed", (-2.0, 2.0)),
                Signal(x2, "m", "mass 2 position", (-0.5, 0.5)), Signal(v2, "m/s", "mass 2 speed", (-2.0, 2.0))],
        inputs=[Signal(F, "N", "drive force", (-50.0, 50.0), limits=(-6.0, 6.0))],
        disturbances=[Signal(w, "N", "push on mass 2", (-20.0, 20.0))],
        parameters=[Parameter(m1, 1.0, "kg"), Parameter(m2, 0.5, "kg"), Parameter(k1, 20.0, "N/m"),
                    Parameter(k, 150.0, "N/m"), Parameter(c1, 2.0, "N s/m"), Parameter(c2, 1.0, "N s/m")],
        dynamics=[v1, (F - k1 * x1 - k * (x1 - x2) - c1 * v1) / m1, v2, (k * (x1 - x2) - c2 * v2 + w) / m2],
        flat_output=[x2],
        output_names=["end"],
        quantities=[Quantity("travel", x1 - x2, "m", "spring travel x1 - x2")],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"x2": 1e4, "v2": 1.0}, R=1e-4),
        Ts=0.02, Np=25, duration=3.0,
        reference=Setpoint({"end": [(0.0, 0.0), (0.1, 0.2)]}),
        road=Bump(height=4.0, length=0.4, speed=1.0, start=1.2),
        dfff_bandwidth=5.0,
        controller_options={"mpc-df": {"disturbance_model": "preview", "solver": "daqp"}},
        input_hold="zoh",
        limits={"F": (-6.0, 6.0), "travel": (-0.02, 0.02)},
        description="to 0.2 m through a push; force +-6 N (hard), spring travel +-2 cm (soft)",
    )
