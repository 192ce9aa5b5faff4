"""Four tanks, two pumps (MIMO, Torricelli outflows, levels at 25-36 cm), pump and soft overflow limits that bind.

Pump 1 fills upper tank 3, whose outlet splits into lower tanks 1 (70 %) and 2; pump 2 fills tank 4, which drains
into tank 2. Flat outputs the lower levels (relative degrees 2, 2; a Newton state map). A level step (tank 1 up
6 cm, tank 2 down 5 cm) drives pump 1 to its 10 V limit, pump 2 to 0 V and tank 3 onto its 40 cm soft limit.
Measured (Np = 30, Ts = 2 s): MPC-DF's closed-loop J 1318.9, NMPC-IPOPT's 1318.9, both at the setpoint to
1e-8 cm after 1000 s, tank 3 at most 40 cm + 4e-14.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compare import compare

MODEL = '''
import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Quantity, Scenario, Signal
from flatmpc.references import Setpoint

A1_, A2_, A3_, A4_ = 50.0, 50.0, 30.0, 30.0      # cm^2
a1_, a2_, a3_, a4_ = 0.071, 0.071, 0.10, 0.05    # cm^2
k1_, k2_ = 6.0, 6.0                              # cm^3/(V s)
s_ = 0.7
g_ = 981.0


def build() -> FlatSystem:
    h1, h2, h3, h4 = (ca.SX.sym(n) for n in ("h1", "h2", "h3", "h4"))
    u1, u2 = ca.SX.sym("u1"), ca.SX.sym("u2")
    qd = ca.SX.sym("qd")
    A1, A2, A3, A4, a1, a2, a3, a4, k1, k2, s, g = (
        ca.SX.sym(n) for n in ("A1", "A2", "A3", "A4", "a1", "a2", "a3", "a4", "k1", "k2", "s", "g"))
    q = lambda a, h: a * ca.sqrt(2 * g * h)  # noqa: E731
    return FlatSystem(
        name="quad_tank",
        description="four tanks, two pumps, split outlet of tank 3",
        states=[Signal(h1, "cm", "lower tank 1 level", (5.0, 50.0)),
                Signal(h2, "cm", "lower tank 2 level", (5.0, 50.0)),
                Signal(h3, "cm", "upper tank 3 level", (2.0, 50.0), limits=(0.0, 40.0)),
                Signal(h4, "cm", "upper tank 4 level", (2.0, 50.0), limits=(0.0, 40.0))],
        inputs=[Signal(u1, "V", "pump 1 voltage", (0.0, 12.0), limits=(0.0, 10.0)),
                Signal(u2, "V", "pump 2 voltage", (0.0, 12.0), limits=(0.0, 10.0))],
        disturbances=[Signal(qd, "cm^3/s", "tap into tank 1", (-5.0, 5.0))],
        parameters=[Parameter(A1, A1_, "cm^2", positive=True), Parameter(A2, A2_, "cm^2", positive=True),
                    Parameter(A3, A3_, "cm^2", positive=True), Parameter(A4, A4_, "cm^2", positive=True),
                    Parameter(a1, a1_, "cm^2", positive=True), Parameter(a2, a2_, "cm^2", positive=True),
                    Parameter(a3, a3_, "cm^2", positive=True), Parameter(a4, a4_, "cm^2", positive=True),
                    Parameter(k1, k1_, "cm^3/(V s)", positive=True), Parameter(k2, k2_, "cm^3/(V s)", positive=True),
                    Parameter(s, s_, "1", "split of tank 3's outlet into tank 1", positive=True),
                    Parameter(g, g_, "cm/s^2", positive=True)],
        dynamics=[(s * q(a3, h3) - q(a1, h1) + qd) / A1,
                  ((1 - s) * q(a3, h3) + q(a4, h4) - q(a2, h2)) / A2,
                  (k1 * u1 - q(a3, h3)) / A3,
                  (k2 * u2 - q(a4, h4)) / A4],
        flat_output=[h1, h2],
        output_names=["y1", "y2"],
        quantities=[Quantity("outflow1", q(a1, h1), "cm^3/s"), Quantity("outflow2", q(a2, h2), "cm^3/s")],
    )


def equilibrium(y1: float, y2: float) -> dict:
    import math
    q1 = a1_ * math.sqrt(2 * g_ * y1)
    q2 = a2_ * math.sqrt(2 * g_ * y2)
    q3 = q1 / s_
    q4 = q2 - (1 - s_) * q3
    h3 = (q3 / a3_) ** 2 / (2 * g_)
    h4 = (q4 / a4_) ** 2 / (2 * g_)
    return {"h1": y1, "h2": y2, "h3": h3, "h4": h4, "u1": q3 / k1_, "u2": q4 / k2_}


def scenario() -> Scenario:
    e = equilibrium(30.0, 30.0)
    return Scenario(
        cost=CostWeights(Q={"h1": 1.0, "h2": 1.0, "h3": 0.04, "h4": 0.04}, R=[1.0 / 2e-2**2, 1.0 / 2e-2**2]),
        Ts=2.0, Np=30, duration=400.0,
        x0={k: e[k] for k in ("h1", "h2", "h3", "h4")},
        road="zero",
        dfff_bandwidth=0.02,
        reference=Setpoint({"y1": [(0.0, 30.0), (20.0, 36.0)], "y2": [(0.0, 30.0), (20.0, 25.0)]}),
        description="level step: tank 1 up 6 cm, tank 2 down 5 cm at t = 20 s",
    )
'''


@pytest.mark.slow  # 19 s on the shared 2-core machine (NMPC-IPOPT over 300 steps, the Python MPC-DF step)
def test_limits_bind_hold_settle_and_mpc_df_cost_equals_nmpc(tmp_path: Path) -> None:
    path = tmp_path / "quad_tank.py"
    path.write_text(MODEL)
    comparison = compare(str(path), ["mpc-df", "nmpc-ipopt"], duration=600.0)
    for run in comparison.runs:
        u, x = np.asarray(run.result.u), np.asarray(run.result.x)
        assert np.all(u >= -1e-9) and np.all(u <= 10.0 + 1e-9), run.name
        assert u[:, 0].max() > 10.0 - 1e-6 and u[:, 1].min() < 1e-6, run.name  # both pump limits bind
        assert 40.0 - 0.05 < x[:, 2].max() <= 40.0 + 1e-3, run.name  # the soft overflow limit binds, holds
        assert np.all(np.abs(x[-1, :2] - [36.0, 25.0]) < 2e-3), run.name  # settled at the setpoint [cm]
    J = {r.name: r.cost for r in comparison.runs}
    assert abs(J["mpc-df"] - J["nmpc-ipopt"]) <= 0.005 * J["nmpc-ipopt"]
