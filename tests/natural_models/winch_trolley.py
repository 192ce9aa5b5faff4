"""A trolley with a winch hoisting a load on an elastic steel cable (a test model, MIMO, 8 states).

Trolley at (xt, 0), load at (xL, zL) with zL the depth below the trolley (positive down). The winch
drum (radius r) on the trolley has paid out l = r th of cable; the cable is a linear spring of
axial stiffness EA / l (always taut under the load's weight)::

    d   = sqrt((xL - xt)^2 + zL^2),  T = EA (d - l) / l
    mt xt'' = F - bt xt' + T (xL - xt) / d
    J th''  = r T - tau - bw th'
    mL xL'' = -T (xL - xt) / d
    mL zL'' = mL g - T zL / d

Inputs: trolley force F [N], winch (hoisting) torque tau [N m]; flat outputs xL, zL.
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Quantity, Scenario, Signal
from flatmpc.references import Setpoint
from flatmpc.sensors import Sensor

MT, ML, RD, JD, EA, G = 1000.0, 2000.0, 0.3, 20.0, 2.0e7, 9.81
X0, Z0 = 30.0, 20.0


def rest_state(x: float, z: float) -> dict[str, float]:
    T = ML * G
    l = z / (1.0 + T / EA)
    return {"xt": x, "vt": 0.0, "th": l / RD, "w": 0.0, "xL": x, "vxL": 0.0, "zL": z, "vzL": 0.0}


def build() -> FlatSystem:
    xt, vt, th, w, xL, vxL, zL, vzL = (ca.SX.sym(n) for n in ("xt", "vt", "th", "w", "xL", "vxL", "zL", "vzL"))
    F, tau = ca.SX.sym("F"), ca.SX.sym("tau")
    mt, mL, r, J, ea, bt, bw, g = (ca.SX.sym(n) for n in ("mt", "mL", "r", "J", "EA", "bt", "bw", "g"))
    l = r * th
    d = ca.sqrt((xL - xt) ** 2 + zL**2)
    T = ea * (d - l) / l
    return FlatSystem(
        name="winch_trolley",
        description="trolley + winch, load on an elastic cable; flat outputs the load position",
        states=[
            Signal(xt, "m", "trolley position", (0.0, 60.0)),
            Signal(vt, "m/s", "trolley velocity", (-3.0, 3.0)),
            Signal(th, "rad", "drum angle (cable paid out / r)", (29.9, 89.9)),
            Signal(w, "rad/s", "drum speed", (-10.0, 10.0)),
            Signal(xL, "m", "load horizontal position", (0.0, 60.0)),
            Signal(vxL, "m/s", "load horizontal velocity", (-3.0, 3.0)),
            Signal(zL, "m", "load depth", (9.0, 27.0)),
            Signal(vzL, "m/s", "load vertical velocity", (-3.0, 3.0)),
        ],
        inputs=[
            Signal(F, "N", "trolley force", (-8000.0, 8000.0), limits=(-5000.0, 5000.0)),
            Signal(tau, "N m", "winch torque (hoisting)", (-2000.0, 12000.0), limits=(0.0, 9000.0)),
        ],
        parameters=[
            Parameter(mt, MT, "kg", "trolley mass", positive=True),
            Parameter(mL, ML, "kg", "load mass", positive=True),
            Parameter(r, RD, "m", "drum radius", positive=True),
            Parameter(J, JD, "kg m^2", "drum + motor inertia", positive=True),
            Parameter(ea, EA, "N", "cable axial stiffness EA", positive=True),
            Parameter(bt, 200.0, "N s/m", "trolley viscous friction", positive=True),
            Parameter(bw, 5.0, "N m s", "drum viscous friction", positive=True),
            Parameter(g, G, "m/s^2", "gravity", positive=True),
        ],
        dynamics=[
            vt, (F - bt * vt + T * (xL - xt) / d) / mt,
            w, (r * T - tau - bw * w) / J,
            vxL, -T * (xL - xt) / (d * mL),
            vzL, g - T * zL / (d * mL),
        ],
        flat_output=[xL, zL],
        output_names=["load_x", "load_z"],
        quantities=[Quantity("tension", T, "N", "cable tension"), Quantity("swing", xL - xt, "m", "load offset")],
        sensors=[Sensor("xt", 1e-4), Sensor("th", 1e-4), Sensor("xL", 5e-3), Sensor("zL", 5e-3)],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(
            Q={"xt": 1.0, "vt": 1.0, "th": 1e-2, "w": 1e-2, "xL": 100.0, "vxL": 4.0, "zL": 100.0, "vzL": 4.0},
            R=1e-2,
        ),
        Ts=0.02, Np=50, duration=15.0,
        x0=rest_state(X0, Z0),
        reference=Setpoint({"load_x": [(0.0, X0), (1.0, X0 + 10.0)], "load_z": [(0.0, Z0), (1.0, Z0 - 5.0)]}),
        dfff_bandwidth=1.0,
        description="load moved 10 m across and hoisted 5 m, from 20 m depth",
    )
