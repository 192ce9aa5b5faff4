"""flatmpc export: the exported C takes the Python controller's failure paths step for step.

Each case exports a controller with rows, records the Python step's closed loop (``engine="python"``, the
reference implementation), injects sensor faults into the recorded inputs and steps the Python controller and
the exported C through those same inputs (open loop: :func:`flatmpc.export.replay.record_steps`,
:func:`flatmpc.export.compare_rows`). The faults are honest ways into the paths after a failed QP whose
all-soft recovery cannot help (non-finite QP data: no QP and no recovery at all) and into the input guard:

* quarter car ``highway_bump`` (linear state map): the road preview lost for 6 steps (the QP data are not
  finite, the flat coordinates are): the shifted previous plan on the first three, then the flat chain's LQR
  law; the disturbance lost for a step (z and the input map's u not finite): the shifted plan and the plant's
  LQR law; the state lost for a step: the shifted plan and the last applied u;
* maglev ``coil_start`` (nonlinear state map, its decoupling matrix varies with the coil current): the current
  read as 0 A (outside the maps' verified box: the QP fails, the flat LQR law at once, the input map's u is not
  finite: the plant's LQR law) and as 1 nA (singular decoupling: the plant's LQR law), the state lost;
* tanh motor (slow): its load torque lost for 6 steps (z is not finite: the shifted plan throughout, the
  plant's LQR law on every u), with the angle read outside the verified box.

Passes when every step's status agrees, u and the plan to the export's replay tolerance, and the C's fallback
plan and input fix (``fallback_path``, ``u_fix``) are on every step the ones the Python controller's events
name; each case must reach the paths it is built for.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flatmpc.cgen.render_rows import rows_tolerance
from flatmpc.experiment import Experiment
from flatmpc.export import compare_rows, compiler_or_reason, export_mpc_df, load_library
from flatmpc.export.replay import record_steps
from flatmpc.roads.bump import Bump

NATURAL = Path(__file__).parent / "natural_models"
CC, WHY = compiler_or_reason()
pytestmark = [pytest.mark.skipif(CC is None, reason=f"no C compiler, the exported C cannot be built: {WHY}"),
              pytest.mark.compiled]  # the Python reference runs on its compiled Functions (tests/conftest.py)

SHIFTED, FLAT_LAW = 1, 2
"""The C's fallback plans (``<TAG>_FB_SHIFTED``, ``<TAG>_FB_FLAT_LAW``)."""
NONFINITE, SINGULAR, PLANT_LAW = 1, 2, 4
"""The C's input-fix bits (``<TAG>_U_*``)."""


def _python_paths(events: list, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per step, the fallback plan and the input fix the Python controller's events name (the C's codes)."""
    plan, fix = np.zeros(n, dtype=int), np.zeros(n, dtype=int)
    for e in events:
        if e.kind == "fallback" and e.message.startswith("input map singular"):
            fix[e.step] |= PLANT_LAW
        elif e.kind == "fallback":
            plan[e.step] = FLAT_LAW if "flat chain's LQR law" in e.message else SHIFTED
        elif e.kind == "nonfinite_u":
            fix[e.step] |= NONFINITE | (PLANT_LAW if "plant's LQR law" in e.message else 0)
        elif e.kind == "singular":
            fix[e.step] |= SINGULAR
    return plan, fix


def _replay_with_faults(c: object, res: object, inject: object) -> tuple[object, np.ndarray, np.ndarray]:
    """The recording's inputs with ``inject(x, dbar, preview)``'s faults, through the Python controller and the C."""
    rec = res.recording
    n, Np, nb = rec.n_steps, c.Np, c.n_dbar
    x, d = rec.x.copy(), rec.dbar.copy()
    pv = rec.preview.reshape(n, Np, nb).copy() if c.preview_model else np.zeros((n, Np, nb))
    inject(x, d, pv)
    faulty = record_steps(c, np.arange(n) * c.options.Ts, x, d, pv)
    lib = load_library(res)
    cmp = compare_rows(lib, faulty)
    lib.close()
    tol = float(rows_tolerance(res.data)[0])
    assert cmp.n_status_mismatches == 0, (np.flatnonzero(cmp.status_C != cmp.status_py), cmp.coverage())
    assert cmp.max_rel_u <= tol and cmp.max_rel_plan <= tol, (cmp.max_rel_u, cmp.max_rel_plan, cmp.coverage())
    plan, fix = _python_paths(c.state.events, n)
    assert np.array_equal(cmp.fallback_path, plan), (np.flatnonzero(cmp.fallback_path != plan), cmp.coverage())
    assert np.array_equal(cmp.u_fix, fix), (np.flatnonzero(cmp.u_fix != fix), cmp.coverage())
    return cmp, plan, fix


def test_quarter_car_dropouts_take_the_python_fallbacks_in_the_exported_c(tmp_path):
    exp = Experiment.from_model("quarter_car", scenario="highway_bump", command="export")
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    res = export_mpc_df(c, tmp_path / "qc", experiment=exp)

    def inject(x: np.ndarray, d: np.ndarray, pv: np.ndarray) -> None:
        pv[60:66] = np.nan  # the road preview lost
        d[90] = np.nan  # the disturbance lost
        x[120] = np.nan  # the state lost

    cmp, plan, fix = _replay_with_faults(c, res, inject)
    assert list(plan[60:66]) == [SHIFTED] * 3 + [FLAT_LAW] * 3, cmp.coverage()  # three shifted plans in a row
    assert plan[90] == plan[120] == SHIFTED and fix[90] == NONFINITE | PLANT_LAW and fix[120] == NONFINITE
    assert np.all(cmp.status_C[60:66] == 2) and int(np.sum(cmp.status_C == 2)) == 8, cmp.coverage()


def _natural(model: str, scenario: str | None, duration: float, limits: dict, road: object = None) -> Experiment:
    exp = Experiment.from_model(str(NATURAL / f"{model}.py"), scenario=scenario, duration=duration, limits=limits,
                                road=road, command="export")
    return replace(exp, scenario=replace(exp.scenario, Np=10))


def test_maglev_off_box_and_singular_coil_take_the_python_laws_in_the_exported_c(tmp_path):
    exp = _natural("maglev", "coil_start", 0.2, {"u": (0.0, 15.0)})
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    assert c._guard._check is not None and c._x_lo[2] > 0.0  # a varying decoupling; the box excludes i = 0
    res = export_mpc_df(c, tmp_path / "maglev", experiment=exp)

    def inject(x: np.ndarray, d: np.ndarray, pv: np.ndarray) -> None:
        x[30, 2] = 0.0  # the coil current read as 0 A
        x[31, 2] = 1e-9  # and as 1 nA
        x[50] = np.nan  # the state lost

    cmp, plan, fix = _replay_with_faults(c, res, inject)
    assert plan[30] == FLAT_LAW and fix[30] == NONFINITE | PLANT_LAW, cmp.coverage()  # outside the box at once
    assert fix[31] == SINGULAR | PLANT_LAW, cmp.coverage()
    assert plan[50] == SHIFTED and fix[50] == NONFINITE, cmp.coverage()


@pytest.mark.slow
def test_tanh_motor_lost_load_takes_the_python_fallbacks_in_the_exported_c(tmp_path):
    load = Bump(height=0.01, length=0.1, speed=1.0, start=0.2)
    exp = _natural("tanh_motor", None, 0.6, {"u": (-1.2, 1.2), "w": (-8.0, 8.0)}, load)
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    res = export_mpc_df(c, tmp_path / "motor", experiment=exp)

    def inject(x: np.ndarray, d: np.ndarray, pv: np.ndarray) -> None:
        d[40:46] = np.nan  # the load torque lost
        x[41, 0] = 1.2 * c._x_hi[0]  # the angle read outside the verified box

    cmp, plan, fix = _replay_with_faults(c, res, inject)
    assert np.all(plan[40:46] == SHIFTED) and np.all(fix[40:46] == NONFINITE | PLANT_LAW), cmp.coverage()
