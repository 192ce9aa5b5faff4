"""MPC-DF in closed loop: the paper's experiment (golden metrics) and regulation of other models.

The golden file ``tests/golden/mpc_df_paper.json`` holds peak and RMS of the paper's four
quantities, the share of steps with the v bound active and the fallback count, for both
disturbance models, with the scenario's weights (models/quarter_car.py) and ProxSuite.
Tolerance: relative 1e-4 (the QP is solved to 1e-9 on the scaled problem; the metrics move by
< 1e-6 between ProxSuite and DAQP). Regenerate with ``FLATMPC_REGEN_GOLDEN=1 pytest ...``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.mpc_df import make_mpc_df, make_mpc_df_preview
from flatmpc.export import compiler_or_reason
from flatmpc.roads import make_road
from flatmpc.simulation import simulate

GOLDEN = Path(__file__).parent / "golden" / "mpc_df_paper.json"
RTOL = 1e-4
QUANTITIES = ("chassis_displacement", "suspension_deflection", "tire_deflection", "chassis_acceleration")


def paper_metrics(result, v_max: float) -> dict[str, float]:
    """Peak and RMS [SI units] of the paper's quantities, v-bound activity and fallbacks."""
    q = dict(zip(result.quantity_names, result.q.T, strict=False))
    out: dict[str, float] = {}
    for k in QUANTITIES:
        out[f"{k}_peak"] = float(np.max(np.abs(q[k])))
        out[f"{k}_rms"] = float(np.sqrt(np.mean(q[k] ** 2)))
    out["v_bound_active_fraction"] = float(np.mean(np.abs(result.v) >= v_max * (1 - 1e-9)))
    out["fallbacks"] = float(np.sum(result.status == StepStatus.FALLBACK))
    return out


@pytest.fixture(scope="module")
def paper_runs(loaded_model, derived_maps):
    m = loaded_model("quarter_car")
    system, sc, maps = m.system, m.scenario, derived_maps("quarter_car")
    assert (sc.Ts, sc.Np, sc.v_bounds, sc.duration) == (0.005, 5, (-3000.0, 3000.0), 14.0)
    road = make_road("paper")
    runs = {}
    for key, factory in (("paper", make_mpc_df), ("preview", make_mpc_df_preview)):
        c = factory(system, maps, sc)
        r = simulate(system, c, road, sc.duration, sc.Ts)
        runs[key] = (c, r, paper_metrics(r, 3000.0))
    return runs


def test_paper_road_14s_no_fallback(paper_runs) -> None:
    for key, (c, r, met) in paper_runs.items():
        assert r.t[-1] == pytest.approx(14.0) and r.u.shape == (2800, 1), key
        assert met["fallbacks"] == 0 and not c.events, (key, c.events[:3])
        assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.v) <= 3000.0 + 1e-6)


def test_paper_road_golden(paper_runs) -> None:
    got = {k: met for k, (_, _, met) in paper_runs.items()}
    if os.environ.get("FLATMPC_REGEN_GOLDEN") == "1":
        GOLDEN.parent.mkdir(exist_ok=True)
        doc = {"tolerance": {"rtol": RTOL}, "solver": "proxsuite", "weights": "models/quarter_car.py scenario()",
               "metrics": got}
        GOLDEN.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    ref = json.loads(GOLDEN.read_text())
    for key, met in got.items():
        for name, val in met.items():
            assert val == pytest.approx(ref["metrics"][key][name], rel=ref["tolerance"]["rtol"], abs=1e-12), (key, name)


@pytest.mark.parametrize(("model", "overrides"), [
    ("flexible_joint", {"terminal_cost": "dare"}),
    ("two_link_arm", {}),
    ("two_link_arm", {"solver": "daqp", "terminal_cost": "dare"}),
])
def test_regulates_to_origin(loaded_model, derived_maps, model: str, overrides: dict) -> None:
    m = loaded_model(model)
    system, sc, maps = m.system, m.scenario, derived_maps(model)
    c = make_mpc_df(system, maps, sc, **overrides)
    x0 = system.state_vector(dict(sc.x0))
    assert np.max(np.abs(x0)) > 0.1
    r = simulate(system, c, None, sc.duration, sc.Ts, x0=x0)
    assert not c.events and np.all(r.status == StepStatus.OK)
    assert np.max(np.abs(r.x[-1])) < 1e-3 * np.max(np.abs(x0)), r.x[-1]


@pytest.mark.parametrize("engine", ["python", pytest.param("c", marks=[pytest.mark.compiled, pytest.mark.slow])])
def test_flexible_joint_is_relinearized(loaded_model, derived_maps, engine: str) -> None:
    """Nonlinear state map: S follows the state, and the scaled H the QP uses is rebuilt from it (both
    engines: with the C step, ``Hs`` is a view of the C state)."""
    m = loaded_model("flexible_joint")
    if engine == "c" and compiler_or_reason()[0] is None:
        pytest.skip(compiler_or_reason()[1])
    c = make_mpc_df(m.system, derived_maps("flexible_joint"), m.scenario, engine=engine)
    assert c.engine == engine
    H0 = c.Hs.copy()
    c.step(0.0, np.array([1.2, 0.5, 1.3, 0.0]), np.zeros(0), np.zeros((0, 0)))
    assert c.last_status == StepStatus.OK and not c.linear
    assert np.max(np.abs(c.Hs - H0)) > 1e-6 * np.max(np.abs(H0))
    assert "linearized" in c.describe()
    c.reset()
    assert np.array_equal(c.Hs, H0)  # reset restores the constructed Hessian
