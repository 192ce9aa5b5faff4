"""Two cascaded water tanks, pump into the upper tank; flat output the lower tank's level h2.

The laboratory rig is the quadruple-tank process of K. H. Johansson, "The quadruple-tank
process: a multivariable laboratory process with an adjustable zero", IEEE Trans. Control
Systems Technology 8(3):456-465, 2000 (Table I, operating point P-), used as its cascade: pump 2
with all of its flow into tank 3 (gamma_2 = 0), which drains into tank 1 below it; pump 1 off.
Here the upper tank's level is h1 (state ``h_upper``, Johansson's tank 3) and the lower's h2
(state ``h_lower``, his tank 1; the flat output is named ``h2``)::

    A1 h1' = k u - a1 sqrt(2 g h1) + 0            (upper tank, pump inflow k u)
    A2 h2' = a1 sqrt(2 g h1) - a2 sqrt(2 g h2) + qd  (lower tank, plus a disturbance inflow qd)

Values, in the paper's units (cm, s): A1 = A2 = 28 cm^2, a1 = a2 = 0.071 cm^2 (outlet holes),
k = 3.35 cm^3/(V s) (pump 2 at P-), g = 981 cm/s^2; the tanks are 20 cm tall. Centimetres also
keep the Newton state map's round trip at 1e-13 relative: h1 moves by ~56 s times the residual
of h2' [cm/s]. The pump voltage range 0..10 V is ours
(the paper's operating points use 3 V). qd is a tap into the lower tank (our addition, e.g. a
leak or a second feed; zero in the scenario).

Flat output h2, relative degree 2: ``h2' = (a1 sqrt(2 g h1) - a2 sqrt(2 g h2) + qd) / A2`` and
``h2''`` holds u. The state map inverts the square-root outflow (Newton), its Jacobian
``dh2'/dh1 = a1 g / (A2 sqrt(2 g h1))`` blows up at h1 = 0: the maps are singular at the empty
tanks (x = 0), and every level is held by a nonzero pump voltage, so the rig is controlled
around a reference (``scenario().reference``), never around the origin.
"""

from __future__ import annotations

import casadi as ca

from flatmpc.references import Setpoint
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.system import FlatSystem, Parameter, Quantity, Signal

A_TANK = 28.0  # tank cross-section [cm^2] (Johansson 2000, A1 = A3 = 28 cm^2)
A_OUT1 = 0.071  # upper tank's outlet hole [cm^2] (Johansson's a3 = 0.071 cm^2)
A_OUT2 = 0.071  # lower tank's outlet hole [cm^2] (Johansson's a1 = 0.071 cm^2)
K_PUMP = 3.35  # pump flow constant [cm^3/(V s)] (k2 = 3.35 cm^3/(V s) at P-)
G = 981.0  # gravity [cm/s^2]
H_MIN = 4.0  # lowest level of the verification box [cm] (below it Newton's seed leaves the domain)
H_MAX = 20.0  # tank height [cm]


def build() -> FlatSystem:
    """The two-tank cascade with the lower level h2 as flat output."""
    h1, h2 = ca.SX.sym("h_upper"), ca.SX.sym("h_lower")
    u, qd = ca.SX.sym("u"), ca.SX.sym("qd")
    A1, A2, a1, a2, k, g = (ca.SX.sym(n) for n in ("A1", "A2", "a1", "a2", "k", "g"))

    q12 = a1 * ca.sqrt(2 * g * h1)  # outflow of the upper tank into the lower one [cm^3/s]
    q2 = a2 * ca.sqrt(2 * g * h2)  # outflow of the lower tank [cm^3/s]
    return FlatSystem(
        name="two_tank",
        description="two cascaded tanks with square-root outflows (Johansson's quadruple-tank rig), flat output h2",
        states=[
            Signal(h1, "cm", "upper tank level", (H_MIN, H_MAX)),
            Signal(h2, "cm", "lower tank level", (H_MIN, H_MAX)),
        ],
        inputs=[Signal(u, "V", "pump voltage", (0.0, 10.0))],
        disturbances=[Signal(qd, "cm^3/s", "disturbance inflow into the lower tank", (-2.0, 2.0))],
        parameters=[
            Parameter(A1, A_TANK, "cm^2", "upper tank cross-section", positive=True),
            Parameter(A2, A_TANK, "cm^2", "lower tank cross-section", positive=True),
            Parameter(a1, A_OUT1, "cm^2", "upper tank outlet hole", positive=True),
            Parameter(a2, A_OUT2, "cm^2", "lower tank outlet hole", positive=True),
            Parameter(k, K_PUMP, "cm^3/(V s)", "pump flow constant", positive=True),
            Parameter(g, G, "cm/s^2", "gravity", positive=True),
        ],
        dynamics=[(k * u - q12) / A1, (q12 - q2 + qd) / A2],
        flat_output=[h2],
        output_names=["h2"],
        quantities=[
            Quantity("h2_level", h2, "cm", "lower tank level"),
            Quantity("pump_flow", k * u, "cm^3/s", "pump flow k u"),
            Quantity("outflow", q2, "cm^3/s", "outflow of the lower tank"),
        ],
    )


def equilibrium_upper_level(h2: float) -> float:
    """The upper level h1 [cm] that holds the lower level h2 [cm] at rest (qd = 0): a1^2 h1 = a2^2 h2."""
    return (A_OUT2 / A_OUT1) ** 2 * h2


def scenario() -> Scenario:
    """Level steps 10 cm -> 15 cm (t = 50 s) -> 12 cm (t = 300 s), each a 120 s planned motion.

    The setpoint's transitions are rest-to-rest flat trajectories (``Setpoint(...,
    transition=120)``), so every controller gets z_ref and the feedforward v_ref = h2''. The
    linearized time constant at 10 cm is (A/a) sqrt(2 h / g) = 56 s; Ts = 1 s and a 30 s horizon.
    Bryson weights: 0.5 cm on h2, 5 cm on h1, v = h2'' of 2e-3 cm/s^2 (what a 5 cm move over
    120 s needs at its peak).
    """
    h0 = 10.0
    return Scenario(
        cost=CostWeights(Q={"h_upper": 1.0 / 5.0**2, "h_lower": 1.0 / 0.5**2}, R=1.0 / 2.0e-3**2),
        Ts=1.0,
        Np=30,
        duration=500.0,
        x0={"h_upper": equilibrium_upper_level(h0), "h_lower": h0},
        road="zero",
        dfff_bandwidth=0.1,
        reference=Setpoint({"h2": [(0.0, h0), (50.0, 15.0), (300.0, 12.0)]}, transition=120.0),
        description="Johansson's quadruple-tank rig as a two-tank cascade; level steps with planned transitions",
    )
