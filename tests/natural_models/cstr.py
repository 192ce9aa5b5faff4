"""Exothermic CSTR with an Arrhenius rate, cooled through a jacket (a test model).

States: concentration of A c_A [mol/L], reactor temperature T [K]; input: coolant temperature
T_c [K]. The first-order exothermic reaction A -> B with rate k(T) c_A, k(T) = k0 exp(-E_R / T)::

    c_A' = q/V (c_Af - c_A) - k(T) c_A
    T'   = q/V (T_f - T) + dH_rho_cp k(T) c_A + UA_V (T_c - T)

(q/V the dilution rate, dH_rho_cp = -dH / (rho c_p), UA_V = UA / (V rho c_p); the classic
Seborg / Henson reactor in seconds). Flat output c_A (relative degree 2 = nx): T_c enters c_A''
through T' with the gain ``-c_A k'(T) UA_V``, which vanishes only at c_A = 0, outside the box.
The state map needs ``T = E_R / ln(k0 c_A / (q/V (c_Af - c_A) - c_A'))``: the box keeps the rate
positive. Operating point c_A = 0.5 mol/L, T = 350 K, T_c = 300 K.

``scenario()``: a planned concentration change 0.5 -> 0.4 mol/L (higher conversion, hotter)
over 40 s from t = 10 s with the coolant limited to [285, 305] K: the upper limit binds while
the reactor heats up (about 15 s) and the lower one while it is caught before it runs away (about
25 s). NMPC-IPOPT holds the new operating point (355.8 K, steady T_c 298.5 K) at Np = 10, 20, 50
(with [290, 305] K it runs away to 400-420 K itself at Np = 10 and 20).
"""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint

COOLANT_LIMITS = (285.0, 305.0)
"""Physical coolant temperature range of the jacket supply [K]."""


def build() -> FlatSystem:
    cA, T, Tc = (ca.SX.sym(n) for n in ("cA", "T", "Tc"))
    qV, cAf, Tf, k0, ER, dH, UA = (ca.SX.sym(n) for n in ("qV", "cAf", "Tf", "k0", "E_R", "dH_rho_cp", "UA_V"))
    k = k0 * ca.exp(-ER / T)
    return FlatSystem(
        name="cstr",
        description="exothermic CSTR with an Arrhenius rate, flat output the concentration",
        states=[
            Signal(cA, "mol/L", "concentration of A", (0.2, 0.8)),
            Signal(T, "K", "reactor temperature", (335.0, 370.0)),
        ],
        inputs=[Signal(Tc, "K", "coolant temperature", (250.0, 350.0), limits=COOLANT_LIMITS)],
        parameters=[
            Parameter(qV, 1.0 / 60.0, "1/s", "dilution rate q/V (100 L/min through 100 L)"),
            Parameter(cAf, 1.0, "mol/L", "feed concentration"),
            Parameter(Tf, 350.0, "K", "feed temperature"),
            Parameter(k0, 7.2e10 / 60.0, "1/s", "pre-exponential factor"),
            Parameter(ER, 8750.0, "K", "activation temperature E/R"),
            Parameter(dH, 5.0e4 / (1000.0 * 0.239), "K L/mol", "adiabatic rise per concentration -dH/(rho c_p)"),
            Parameter(UA, 5.0e4 / (100.0 * 1000.0 * 0.239) / 60.0, "1/s", "jacket coefficient UA/(V rho c_p)"),
        ],
        dynamics=[qV * (cAf - cA) - k * cA, qV * (Tf - T) + dH * k * cA + UA * (Tc - T)],
        flat_output=[cA],
        output_names=["conc"],
    )


def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"cA": 1e4, "T": 1.0}, R=1e2),
        Ts=1.0, Np=20, duration=90.0,
        x0={"cA": 0.5, "T": 350.0},
        dfff_bandwidth=0.2,
        limits={"Tc": COOLANT_LIMITS},
        reference=Setpoint({"conc": [(0.0, 0.5), (10.0, 0.4)]}, transition=40.0),
        description="planned concentration change 0.5 -> 0.4 mol/L over 40 s; coolant within [285, 305] K",
    )
