"""MPC-DF's C step with QP rows for a constant within-sample feedback (a linear plant under input limits).

The Python step of a linear plant keeps its constructed stage hold (nothing to re-discretize, no residual);
``engine="auto"`` runs the same C step with rows built with its fixed-hold flag (flatmpc/cgen/rows_step.py,
controllers/mpc_df/c_engine_rows.py ``fixed_hold``). The Python step stays the reference: every closed-loop
input and whole plan equals the Python step's to 1e-9 relative, with the same QP solves and events, on our own
linear plants (tests/models_rows/): the two-mass spring chain (a hard force limit that binds, a soft travel
limit on a quantity, a previewed push: the u-held prediction's drift), the same with the v-held prediction, with
a hard travel row and under the paper disturbance model (dbar held over the horizon), and the MIMO thermal
zones in kelvin (both heaters' [0, Pmax] binding, no disturbance, an operating point at 300 K), also with a soft
temperature limit, and two spring-coupled carts with their own limited motors (MIMO with a previewed gust, soft
speed limits).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled.codegen import find_compiler
from flatmpc.controllers.mpc_df.options import StateConstraint
from flatmpc.experiment import Experiment
from flatmpc.export.replay import record

HERE = Path(__file__).parent
CHAIN = str(HERE / "models_rows" / "spring_chain.py")
ZONES = str(HERE / "models_rows" / "thermal_zones.py")
CARTS = str(HERE / "models_rows" / "linear_carts.py")

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")
pytestmark = pytest.mark.compiled  # the generated-C path (tests/conftest.py)

HARD_TRAVEL = {"state_constraints": (StateConstraint({"x1": 1.0, "x2": -1.0}, lo=-0.025, hi=0.025, name="travel"),)}


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / (1.0 + np.abs(b))))


@needs_cc
@pytest.mark.parametrize(("model", "opts", "limits"), [
    (CHAIN, {}, None),
    (CHAIN, {"prediction_hold": "v", "hold_update_tol": None}, None),
    (CHAIN, {"hold_update_tol": None, **HARD_TRAVEL}, None),
    (CHAIN, {"disturbance_model": "paper"}, None),
    (ZONES, {}, None),
    (ZONES, {}, {"P1": (0.0, 400.0), "P2": (0.0, 400.0), "T1": (250.0, 306.2)}),
    (CARTS, {}, None),
])
def test_the_fixed_hold_c_step_equals_the_python_step(model: str, opts: dict, limits: dict | None) -> None:
    """Closed loops with the input limits binding: u and the whole plan per step to 1e-9, the same QP solves,
    fallbacks and events; no re-discretization in either."""
    exp = Experiment.from_model(model)
    if limits is not None:
        import dataclasses

        exp = dataclasses.replace(exp, scenario=dataclasses.replace(exp.scenario, limits=limits))
    cp = exp.make_controller("mpc-df", engine="python", **opts)
    cc = exp.make_controller("mpc-df", engine="auto", **opts)
    assert cp.engine == "python" and cc.engine == "c", cc.engine_reason
    assert cc._engine.rows and cc._engine.k.fixed_hold
    rec_p, rp = record(exp, cp, plan=True)
    rec_c, rc = record(exp, cc, plan=True)
    assert _rel(rc.u, rp.u) <= 1e-9 and _rel(rec_c.u, rec_p.u) <= 1e-9
    scale = np.maximum(np.abs(rec_p.plan), np.asarray(cp.Dv)[None, :])
    assert float(np.max(np.abs(rec_c.plan - rec_p.plan) / scale)) <= 1e-9
    assert cc.n_qp == cp.n_qp >= 100 and cc.n_hold_updates == cp.n_hold_updates == 0
    assert cc.n_fallbacks == cp.n_fallbacks
    assert [(e.k, e.kind) for e in cc.events] == [(e.k, e.kind) for e in cp.events]
    lo, hi = np.asarray(cp.u_min, dtype=float), np.asarray(cp.u_max, dtype=float)
    at = np.isclose(rp.u, lo, atol=1e-6) | np.isclose(rp.u, hi, atol=1e-6)
    assert np.all(np.sum(at, axis=0) >= 2), np.sum(at, axis=0)  # every limited input binds


@needs_cc
def test_the_soft_travel_limit_binds_and_the_drift_is_the_kernels() -> None:
    """The spring chain's push would drive the travel beyond 2 cm; the C step's soft rows hold it at the limit
    (they change the loop), and its u-held prediction has the drift of the previewed push (has_drift)."""
    import dataclasses

    exp = Experiment.from_model(CHAIN)
    cc = exp.make_controller("mpc-df")
    assert cc.engine == "c" and cc.terms.Pd is not None and cc._engine.flags[3] == 1.0
    r = exp.run(cc)
    travel = np.abs(r.x[:, 0] - r.x[:, 2])
    free = dataclasses.replace(exp, scenario=dataclasses.replace(exp.scenario, limits={"F": (-6.0, 6.0)}))
    cf = free.make_controller("mpc-df")
    r_free = free.run(cf)
    assert cf.engine == "c" and cf.n_state_rows == 0
    assert np.max(np.abs(r_free.x[:, 0] - r_free.x[:, 2])) > 0.021
    assert 0.0199 <= np.max(travel) <= 0.0201


@needs_cc
def test_a_reset_fixed_hold_engine_reproduces_its_first_run() -> None:
    exp = Experiment.from_model(ZONES)
    c = exp.make_controller("mpc-df")
    r1, r2 = exp.run(c), exp.run(c)
    assert c.engine == "c" and _rel(r2.u, r1.u) <= 1e-12
    assert "one C call with QP rows" in c.describe() and "constructed stage hold" in c.describe()


