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
* tanh motor (slow): its load torque lost for 6 steps (z is not finite: the shifted plan throughout, "no flat
  law at this point" where the angle is read outside the verified box, the plant's LQR law on every u);
* two carts of our own whose motors' gain 1 + p1 vanishes at p1 = -1 m (slow; a linear state map, two inputs,
  the decoupling matrix (1 + p1) / m I): cart 1 read where the screen |det B| / ||B||_F cannot prove the point
  regular but the smallest singular value does (no fix: the C computes that value from the generated
  decoupling matrix), and where it is singular (the plant's LQR law);
* the drag cart (tests/models_rows/drag_cart.py, slow) under a stepped setpoint, its gust preview lost after
  the step: the flat law aims at the reference at the step's time (``<tag>_set_fallback_target``).

Runtimes (2 workers, load 3.8): quarter car 18 s, maglev 18 s; the slow ones 10-22 s.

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
NONFINITE, SINGULAR, PLANT_LAW, REACH = 1, 2, 4, 8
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
            fix[e.step] |= REACH if "then the inputs asked beyond their limits" in e.message else 0
        elif e.kind == "clip" and "clipped to the limit in v's direction" in e.message:
            fix[e.step] |= REACH | (NONFINITE if "the input map has no u" in e.message else SINGULAR)
        elif e.kind == "singular":
            fix[e.step] |= SINGULAR
    return plan, fix


def _faulty_inputs(c: object, res: object, inject: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The recording's x, dbar and preview (n, Np, n_dbar) with ``inject(x, dbar, preview)``'s faults."""
    rec = res.recording
    n, Np, nb = rec.n_steps, c.Np, c.n_dbar
    x, d = rec.x.copy(), rec.dbar.copy()
    pv = rec.preview.reshape(n, Np, nb).copy() if c.preview_model else np.zeros((n, Np, nb))
    inject(x, d, pv)
    return x, d, pv


def _replay_with_faults(c: object, res: object, inject: object,
                        u_tol: object = None) -> tuple[object, np.ndarray, np.ndarray, object]:
    """The recording's inputs with ``inject(x, dbar, preview)``'s faults, through the Python controller and the C
    (``u_tol(k)``: step k's tolerance on u, else the export's replay tolerance): the comparison, the Python
    controller's fallback plans and input fixes per step, its recording."""
    n = res.recording.n_steps
    faulty = record_steps(c, np.arange(n) * c.options.Ts, *_faulty_inputs(c, res, inject))
    lib = load_library(res)
    cmp = compare_rows(lib, faulty)
    lib.close()
    tol = float(rows_tolerance(res.data)[0])
    assert cmp.n_status_mismatches == 0, (np.flatnonzero(cmp.status_C != cmp.status_py), cmp.coverage())
    limit = np.array([tol if u_tol is None else u_tol(k) for k in range(n)])
    assert np.all(cmp.rel_u <= limit) and cmp.max_rel_plan <= tol, (cmp.max_rel_u, cmp.max_rel_plan, cmp.coverage())
    plan, fix = _python_paths(c.state.events, n)
    assert np.array_equal(cmp.fallback_path, plan), (np.flatnonzero(cmp.fallback_path != plan), cmp.coverage())
    assert np.array_equal(cmp.u_fix, fix), (np.flatnonzero(cmp.u_fix != fix), cmp.coverage())
    return cmp, plan, fix, faulty


@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_quarter_car_dropouts_take_the_python_fallbacks_in_the_exported_c(tmp_path):
    exp = Experiment.from_model("quarter_car", scenario="highway_bump", command="export")
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    res = export_mpc_df(c, tmp_path / "qc", experiment=exp)

    def inject(x: np.ndarray, d: np.ndarray, pv: np.ndarray) -> None:
        pv[60:66] = np.nan  # the road preview lost
        d[90] = np.nan  # the disturbance lost
        x[120] = np.nan  # the state lost

    cmp, plan, fix, _ = _replay_with_faults(c, res, inject)
    assert list(plan[60:66]) == [SHIFTED] * 3 + [FLAT_LAW] * 3, cmp.coverage()  # three shifted plans in a row
    assert plan[90] == plan[120] == SHIFTED and fix[90] == NONFINITE | PLANT_LAW and fix[120] == NONFINITE
    assert np.all(cmp.status_C[60:66] == 2) and int(np.sum(cmp.status_C == 2)) == 8, cmp.coverage()


def _natural(model: str, scenario: str | None, duration: float, limits: dict, road: object = None) -> Experiment:
    exp = Experiment.from_model(str(NATURAL / f"{model}.py"), scenario=scenario, duration=duration, limits=limits,
                                road=road, command="export")
    return replace(exp, scenario=replace(exp.scenario, Np=10))


@pytest.mark.slow  # 14 s: the nonlinear export's compile
def test_maglev_off_box_and_singular_coil_take_the_python_laws_in_the_exported_c(tmp_path):
    exp = _natural("maglev", "coil_start", 0.2, {"u": (0.0, 15.0)})
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    assert c._guard._check is not None and c._x_lo[2] > 0.0  # a varying decoupling; the box excludes i = 0
    res = export_mpc_df(c, tmp_path / "maglev", experiment=exp)

    def inject(x: np.ndarray, d: np.ndarray, pv: np.ndarray) -> None:
        x[30, 2] = 0.0  # the coil current read as 0 A
        x[31, 2] = 1e-9  # and as 1 nA
        x[50] = np.nan  # the state lost

    cmp, plan, fix, _ = _replay_with_faults(c, res, inject)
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

    cmp, plan, fix, _ = _replay_with_faults(c, res, inject)
    assert np.all(plan[40:46] == SHIFTED) and np.all(fix[40:46] == NONFINITE | PLANT_LAW), cmp.coverage()


WEAKENING_CARTS = '''"""Two coupled carts, one motor each, both motors' gain falling with cart 1's position."""

import casadi as ca

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal


def build() -> FlatSystem:
    p1, w1, p2, w2, F1, F2 = (ca.SX.sym(n) for n in ("p1", "w1", "p2", "w2", "F1", "F2"))
    m, k, c = (ca.SX.sym(n) for n in ("m", "k", "c"))
    g = 1.0 + p1  # both motors' gain [1]: singular at p1 = -1 m, outside the states' range
    return FlatSystem(
        name="weakening_carts",
        description="two coupled carts, one motor each, both motors' gain 1 + p1",
        states=[Signal(p1, "m", "cart 1 position", (-0.5, 0.5)), Signal(w1, "m/s", "cart 1 speed", (-2.0, 2.0)),
                Signal(p2, "m", "cart 2 position", (-0.5, 0.5)), Signal(w2, "m/s", "cart 2 speed", (-2.0, 2.0))],
        inputs=[Signal(F1, "N", "motor 1 force", (-50.0, 50.0), limits=(-20.0, 20.0)),
                Signal(F2, "N", "motor 2 force", (-50.0, 50.0), limits=(-20.0, 20.0))],
        parameters=[Parameter(m, 2.0, "kg", "cart mass", positive=True),
                    Parameter(k, 20.0, "N/m", "coupling spring", positive=True),
                    Parameter(c, 1.0, "N s/m", "friction", positive=True)],
        dynamics=[w1, (g * F1 - k * (p1 - p2) - c * w1) / m, w2, (g * F2 - k * (p2 - p1) - c * w2) / m],
        flat_output=[p1, p2],
        output_names=["pos1", "pos2"],
    )


def scenario() -> Scenario:
    return Scenario(cost=CostWeights(Q={"p1": 1e3, "w1": 1.0, "p2": 1e3, "w2": 1.0}, R=1e-4), Ts=0.01, Np=10,
                    duration=0.6, x0={"p1": 0.3, "p2": -0.3}, limits={"F1": (-20.0, 20.0), "F2": (-20.0, 20.0)})
'''
"""Our model for the decoupling check's singular values (module docstring), written into the test's folder."""


@pytest.mark.slow
def test_a_singular_value_check_where_the_screen_cannot_decide_runs_in_the_exported_c(tmp_path):
    path = tmp_path / "weakening_carts.py"
    path.write_text(WEAKENING_CARTS)
    exp = Experiment.from_model(str(path), command="export")
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    guard, m = c._guard, float(c.p[0])
    tol = guard.regular_above
    res = export_mpc_df(c, tmp_path / "carts", experiment=exp)
    assert res.data.fallback["check"] == 2  # two inputs: the screen, else the generated matrix's singular values
    # the gain (1 + p1) / m at these steps, in units of the singular tolerance. At 38 the plan's request is 40 N
    # from the last input: the target law's direction test (InputGuard.target_law) is decided. Where the plan
    # holds both inputs at their limits (steps 26-35) the request differs from the last input by its rounding
    # (1e-6 N, amplified 1e6 by the gain) and that test by the rounding too: the two steps may part there.
    cases = {20: 1.2, 38: 0.5}

    def inject(x: np.ndarray, d: np.ndarray, pv: np.ndarray) -> None:
        for k, f in cases.items():
            x[k, 0] = -1.0 + m * f * tol
            screen, sigma = guard.screen(x[k], np.zeros(2), d[k]), guard.measure(x[k], np.zeros(2), d[k])
            assert screen < tol and (sigma > tol) == (f > 1.0), (k, screen, sigma, tol)  # the screen cannot decide

    rec = res.recording
    tol_u = float(rows_tolerance(res.data)[0])
    lib = load_library(res)
    cmp = compare_rows(lib, rec)  # the recorded closed loop first: no failure path in it
    lib.close()
    assert cmp.max_rel_u <= tol_u and cmp.n_status_mismatches == 0 and not cmp.u_fix.any()
    # the injected steps' u = m (v - a(x)) / (1 + p1) multiplies the plan's rounding by m / (1 + p1), ~1e6 here
    amplified = 1.0 / (1.2 * tol)
    cmp, _, fix, _ = _replay_with_faults(c, res, inject, u_tol=lambda k: tol_u * (amplified if k in cases else 1.0))
    assert fix[20] == 0 and cmp.status_C[20] == 0, cmp.coverage()  # regular by its singular values: u as mapped
    assert fix[38] == SINGULAR | PLANT_LAW and cmp.status_C[38] == 2, cmp.coverage()


@pytest.mark.slow
def test_the_flat_law_aims_at_a_moving_reference_at_the_steps_time(tmp_path):
    """The drag cart (tests/models_rows/drag_cart.py) stepped from 0 to 0.3 m at 1 s, the gust preview lost for 6
    steps after the step: the flat law's target is the reference at each step's t, passed to the C with
    <tag>_set_fallback_target (the recording's ``target``); the C with the target at t = 0 (the constructed
    setpoint 0 m) applies another v on the flat-law steps."""
    from flatmpc.references import Setpoint

    exp = Experiment.from_model(str(Path(__file__).parent / "models_rows" / "drag_cart.py"), command="export")
    ref = Setpoint({"position": [(0.0, 0.0), (1.0, 0.3)]})
    c = exp.make_controller("mpc-df", engine="python", solver="daqp", reference=ref)
    res = export_mpc_df(c, tmp_path / "ref", experiment=exp)
    k0 = round(1.2 / c.options.Ts)

    def inject(x: np.ndarray, d: np.ndarray, pv: np.ndarray) -> None:
        pv[k0:k0 + 6] = np.nan  # the gust preview lost

    cmp, plan, _, faulty = _replay_with_faults(c, res, inject)
    law = np.flatnonzero(plan == FLAT_LAW)
    assert list(law) == [k0 + 3, k0 + 4, k0 + 5], cmp.coverage()
    assert np.ptp(faulty.target[:, 0]) > 0.2 and np.all(faulty.target[law, 0] == faulty.target[-1, 0])
    lib = load_library(res)
    stale = compare_rows(lib, replace(faulty, target=None))  # the target of t = 0 on every step
    lib.close()
    assert np.all(stale.rel_u[law] > 1e-6) and stale.max_rel_u > 1e-3, stale.rel_u[law]
