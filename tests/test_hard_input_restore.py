"""A start whose applied input exceeds its hard limit is restored by the QP step (iterated.HARD_TOL).

On a binding step the samples' iterations start from the shifted previous plan; where the state moved, that
plan's first input, u = input_map(x, v_0, dbar), lies beyond the limit. Its QP step (the limit linearized there)
returns the input to the limit, but the merit's penalty on the excess (soft_penalty, l1 = 1e4 per width) is not
exact where the cost is large, so the step did not lower the merit and the start was kept: the applied input was
clipped (a trial's oil heater asked 8009-8016 W of 8000 W on 6 steps). Now a step that halves the start's excess
is taken. Our own thermal store (an Arrhenius-type conductance, the heater at its 6000 W limit for the first
steps of a 50 K step): no clip, the Python step and the C step equal.
"""

from __future__ import annotations

import collections

import numpy as np
import pytest

from flatmpc.experiment import Experiment

_MODEL = '''
import casadi as ca
from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.references import Setpoint


def build():
    T1, T2, P = ca.SX.sym("T_h"), ca.SX.sym("T_s"), ca.SX.sym("P")
    C1, C2, G0, Tr, B, k, Ta = (ca.SX.sym(n) for n in ("C_h", "C_s", "G_ref", "T_ref", "B", "k_loss", "T_a"))
    G = G0 * ca.exp(B * (1.0 / Tr - 1.0 / T1))
    return FlatSystem(
        name="thermal_store",
        states=[Signal(T1, "K", "heater temperature", (340.0, 560.0)),
                Signal(T2, "K", "store temperature", (330.0, 500.0))],
        inputs=[Signal(P, "W", "heater power", (-1000.0, 12000.0), limits=(0.0, 6000.0))],
        parameters=[Parameter(C1, 8.0e3, "J/K"), Parameter(C2, 3.0e4, "J/K"), Parameter(G0, 150.0, "W/K"),
                    Parameter(Tr, 420.0, "K"), Parameter(B, 900.0, "K"), Parameter(k, 8.0, "W/K"),
                    Parameter(Ta, 295.0, "K")],
        dynamics=[(P - G * (T1 - T2)) / C1, (G * (T1 - T2) - k * (T2 - Ta)) / C2],
        flat_output=[T2],
        output_names=["store"],
    )


def scenario():
    return Scenario(cost=CostWeights(Q={"T_h": 1.0, "T_s": 100.0}, R=1e-6), Ts=5.0, Np=20, duration=400.0,
                    x0={"T_h": 352.0, "T_s": 350.0}, road="zero",
                    reference=Setpoint({"store": [(0.0, 350.0), (10.0, 400.0)]}))
'''


@pytest.fixture(scope="module")
def experiment(tmp_path_factory: pytest.TempPathFactory) -> Experiment:
    p = tmp_path_factory.mktemp("store") / "thermal_store.py"
    p.write_text(_MODEL)
    return Experiment.from_model(str(p))


def _run(exp: Experiment, engine: str) -> tuple[object, object]:
    c = exp.make_controller("mpc-df", engine=engine)
    return c, exp.run(c)


def test_the_applied_input_stays_at_its_limit_without_a_clip(experiment: Experiment) -> None:
    c, r = _run(experiment, "python")
    kinds = collections.Counter(e.kind for e in c.events)
    assert kinds.get("clip", 0) == 0, [e.message for e in c.events]
    assert np.sum(r.u[:, 0] >= 6000.0 - 1e-9) >= 3  # the limit binds
    assert abs(r.x[-1, 1] - 400.0) < 2.0  # and the store nears its setpoint (398.98 K at 400 s, settling)


@pytest.mark.compiled
@pytest.mark.slow  # the C step's compile
def test_the_c_step_restores_as_the_python_step(experiment: Experiment) -> None:
    cp, rp = _run(experiment, "python")
    cc, rc = _run(experiment, "c")
    assert cc.engine == "c" and cc.n_qp == cp.n_qp
    assert np.max(np.abs(rc.u - rp.u)) <= 1e-9 * np.max(np.abs(rp.u))
    assert not any(e.kind == "clip" for e in cc.events)
