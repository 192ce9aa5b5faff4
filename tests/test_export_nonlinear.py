"""flatmpc export of MPC-DF's step with QP rows for a nonlinear state map: the exported C replays the Python step.

Each case exports one controller (the Python step records its closed loop with the whole plan per step,
``engine="python"``, the reference implementation), builds the exported C and replays the recording through
it with ctypes and through the exported test harness: every step's u and plan equal to 1e-9 relative (or
``NU eps cond(Hsoft)``), the same status, QP solves and re-discretizations. Cases: the magnetic levitation
switched on at 1 mA and lifted to a constant 1 cm setpoint (tests/natural_models/maglev.py, u in [0, 15] V
binding, Np = 10), the tanh-friction motor back from 1 rad under a load torque step (u in [-1.2, 1.2] V
binding, its speed under a soft +-8 rad/s limit) and the MIMO lagged carts (tests/natural_models/: both force
limits binding, a soft speed limit; slow); the maglev again with the generated exponentials' limit set
below its norms, so that every re-discretization squares beyond the generated squarings in C; the motor
under a hard speed band it cannot reach at once (the all-soft recovery in C); the motor's stepped setpoint as
a run-time reference. Then the refusals.
"""

from __future__ import annotations

import ctypes
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flatmpc.cgen.data import NonlinearExportData
from flatmpc.cgen.render_rows import rows_tolerance
from flatmpc.errors import ConfigurationError
from flatmpc.experiment import Experiment
from flatmpc.export import (
    RowsLibrary,
    build_program,
    compare_rows,
    compiler_or_reason,
    export_mpc_df,
    load_library,
    read_replay,
    run_program,
)
from flatmpc.roads.bump import Bump

NATURAL = Path(__file__).parent / "natural_models"
CC, WHY = compiler_or_reason()
needs_cc = pytest.mark.skipif(CC is None, reason=f"no C compiler, the exported C cannot be built: {WHY}")
pytestmark = pytest.mark.compiled  # the Python reference runs on its compiled Functions (tests/conftest.py)

LOAD_STEP = Bump(height=0.01, length=0.1, speed=1.0, start=0.2)
"""A 0.01 N m load torque on the motor for 0.1 s from 0.2 s (dbar and its derivative through the step)."""
CASES = {
    "maglev": ("maglev", "coil_start", 0.2, {"u": (0.0, 15.0)}, None),
    "tanh_motor": ("tanh_motor", None, 0.6, {"u": (-1.2, 1.2), "w": (-8.0, 8.0)}, LOAD_STEP),
    "lagged_carts": ("lagged_carts", None, 1.0, None, None),
}


def _experiment(case: str) -> Experiment:
    model, scenario, duration, limits, road = CASES[case]
    exp = Experiment.from_model(str(NATURAL / f"{model}.py"), scenario=scenario, duration=duration, limits=limits,
                                road=road, command="export")
    return replace(exp, scenario=replace(exp.scenario, Np=10))


def _export(case: str, out: Path, prepare: object = None) -> tuple[object, object]:
    exp = _experiment(case)
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    if prepare is not None:
        prepare(c)
    return export_mpc_df(c, out, experiment=exp), c


def _check_replay(res: object, c: object, lib: RowsLibrary) -> object:
    cmp = compare_rows(lib, res.recording)
    tol = float(rows_tolerance(res.data)[0])
    assert cmp.max_rel_u <= tol and cmp.max_rel_plan <= tol, (cmp.max_rel_u, cmp.max_rel_plan, cmp.coverage())
    assert cmp.n_status_mismatches == 0
    assert int(cmp.solves.sum()) == c.n_qp and int(cmp.solves.max()) >= 2  # the iterations' QPs, one by one
    assert int(cmp.hold_updates.sum()) == c.n_hold_updates > 0, cmp.coverage()
    lo, hi = np.asarray(c.u_min, dtype=float), np.asarray(c.u_max, dtype=float)
    u = res.recording.u
    assert np.sum(np.isclose(u, lo, rtol=0, atol=1e-9) | np.isclose(u, hi, rtol=0, atol=1e-9)) >= 3
    return cmp


@needs_cc
@pytest.mark.slow  # 11 s and more: an export's compile
@pytest.mark.parametrize("case", ["maglev", "tanh_motor", "lagged_carts"])
def test_the_exported_nonlinear_step_replays_the_python_step(case, tmp_path):
    """The ctypes replay, the exported C harness and bench, a reset, a non-finite measurement."""
    res, c = _export(case, tmp_path / case)
    assert isinstance(res.data, NonlinearExportData) and not res.data.linear
    lib = load_library(res)
    _check_replay(res, c, lib)
    rec = res.recording
    lib.reset()
    first = [lib.step(rec.x[k], rec.dbar[k], rec.preview[k])[0] for k in range(30)]
    lib.reset()
    again = [lib.step(rec.x[k], rec.dbar[k], rec.preview[k])[0] for k in range(30)]
    assert np.array_equal(np.array(first), np.array(again))
    lib.step(rec.x[0], rec.dbar[0], rec.preview[0])
    u, _, status, _ = lib.step(np.full_like(rec.x[1], np.nan), rec.dbar[1], rec.preview[1])
    lib.close()
    assert status == 2 and np.all(np.isfinite(u)) and np.all(u >= c.u_min) and np.all(u <= c.u_max), (status, u)
    tag, tol = res.data.tag, rows_tolerance(res.data)[0]
    code, out = run_program(build_program(res.out_dir, tag, "test"), str(res.files["replay"]), tol, tol)
    assert code == 0 and "PASS" in out and "status mismatches 0" in out, out
    if case == "maglev":
        code, out = run_program(build_program(res.out_dir, tag, "bench"), str(res.files["replay"]), "2")
        assert code == 0 and re.search(r"all steps +\d+ steps +median [0-9.]+ us", out), out
        header = (res.out_dir / f"{tag}.h").read_text()
        assert f"#define {tag.upper()}_LINEAR 0" in header and "flatmpc_nl_step" in header
        assert (res.out_dir / "flatmpc_nl_parts.h").exists() and (res.out_dir / "daqp" / "LICENSE").exists()
        src = (res.out_dir / f"{tag}.c").read_text()
        for head in (f"int {tag}_step(", "static void fallback(", "static int recover("):  # no allocation in step
            body = src[src.index(head):src.index("\n}\n", src.index(head))]
            assert "alloc" not in body and "free(" not in body, head
        kernel = (res.out_dir / "flatmpc_nl_step.c").read_text()
        begin = kernel[kernel.index("int flatmpc_nl_step_begin("):]
        assert "alloc" not in begin and "alloc" not in kernel[kernel.index("static void squared("):
                                                              kernel.index("int flatmpc_nl_step_begin(")]


@needs_cc
@pytest.mark.slow  # the same kernel's squarings run in the default suite in tests/test_mpc_df_c_engine_nonlinear.py
def test_squarings_beyond_the_generated_ones_run_in_the_exported_c(tmp_path):
    """The hold exponential's limit set to a quarter of the constructed norm (in the controller, before the export
    reads it): every re-discretization calls the exponentials again at Ts / 2^j and squares j times, numpy in the
    recorded Python step, C in the export; the replay is equal all the same."""

    def below(c: object) -> None:
        he = c.pred.hold_exp
        he.limit = 0.25 * float(np.max(he.norms(c.pred.hold0.K)))

    res, c = _export("maglev", tmp_path / "sq", below)
    assert c.pred.hold_exp.n_extra_squarings > 0
    lib = load_library(res)
    _check_replay(res, c, lib)
    squared = lib.lib[f"{res.data.tag}_hold_squared"]
    squared.argtypes = [ctypes.c_void_p]
    rec, n = res.recording, 0
    lib.reset()
    for k in range(rec.n_steps):
        lib.step(rec.x[k], rec.dbar[k], rec.preview[k])
        n += squared(lib._ptr)
    lib.close()
    assert n == c.pred.hold_exp.n_extra_squarings  # every one of the Python step's, made in C


@needs_cc
@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_a_reference_that_moves_is_a_run_time_input(tmp_path):
    """The motor's 4 rad step at 50 ms (speed_limit): the recording carries each step's [z_ref; v_ref] (replay
    version 3), the exported step takes it through <tag>_set_reference and computes x_ref in C; u and plan
    equal in the ctypes replay and in the C harness."""
    exp = Experiment.from_model(str(NATURAL / "tanh_motor.py"), scenario="speed_limit", duration=0.6,
                                limits={"u": (-1.2, 1.2), "w": (-8.0, 8.0)}, command="export")
    exp = replace(exp, scenario=replace(exp.scenario, Np=10))
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    res = export_mpc_df(c, tmp_path / "ref", experiment=exp)
    n_ref = c.Np * c.nx + c.NU
    assert res.data.sizes["n_ref"] == n_ref and res.recording.ref.shape == (res.recording.n_steps, n_ref)
    assert read_replay(res.files["replay"]).ref.shape == res.recording.ref.shape
    assert np.ptp(res.recording.ref[:, 0]) > 1.0  # the setpoint moved during the run
    lib = load_library(res)
    cmp = compare_rows(lib, res.recording)
    rec = res.recording
    lib.reset()  # the reference input matters: without it the C holds the constructed reference
    u = np.array([lib.step(rec.x[k], rec.dbar[k], rec.preview[k])[0] for k in range(rec.n_steps)])
    lib.close()
    assert np.max(np.abs(u - rec.u)) > 1e-3 * np.max(np.abs(rec.u))
    tol = rows_tolerance(res.data)[0]
    assert cmp.max_rel_u <= float(tol) and cmp.max_rel_plan <= float(tol) and cmp.n_status_mismatches == 0
    code, out = run_program(build_program(res.out_dir, res.data.tag, "test"), str(res.files["replay"]), tol, tol)
    assert code == 0 and "PASS" in out, out


@needs_cc
@pytest.mark.slow  # an export's compile
def test_x_ref_holds_the_current_disturbance_in_the_exported_c(tmp_path):
    """The motor's step to 4 rad with a load torque through it: x_ref = from_flat(z_ref, dbar) at the current dbar
    held over the horizon, as the prediction sees it, computed in C every step (REF_HOLD); u and plan equal to the
    Python step's."""
    exp = Experiment.from_model(str(NATURAL / "tanh_motor.py"), scenario="speed_limit", duration=0.6,
                                limits={"u": (-1.2, 1.2), "w": (-8.0, 8.0)}, road=LOAD_STEP, command="export")
    exp = replace(exp, scenario=replace(exp.scenario, Np=10))
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    assert c._tracker.holds_dbar
    res = export_mpc_df(c, tmp_path / "hold", experiment=exp)
    assert "#define REF_HOLD 1" in (res.out_dir / f"{res.data.tag}.c").read_text()
    assert np.ptp(res.recording.dbar[:, 0]) > 0.0  # the load moved during the run
    lib = load_library(res)
    cmp = compare_rows(lib, res.recording)
    lib.close()
    tol = float(rows_tolerance(res.data)[0])
    assert cmp.max_rel_u <= tol and cmp.max_rel_plan <= tol and cmp.n_status_mismatches == 0, cmp.coverage()


@pytest.mark.parametrize(("case", "opts", "match"), [
    ("maglev", {"linearization": "state"}, r"linearization='state'.*--set linearization=plan"),
    ("maglev", {"warm_start": False}, r"warm_start=False.*--set warm_start=True"),
    pytest.param("tanh_motor", {"disturbance_model": "preview"},
                 r"drift.*--set disturbance_model=paper.*--set prediction_hold=v",
                 marks=pytest.mark.slow),  # a controller built for its message: about 8 s
])
def test_unsupported_nonlinear_configurations_say_what_and_what_to_do(case, opts, match, tmp_path):
    exp = _experiment(case)
    c = exp.make_controller("mpc-df", engine="python", solver="daqp", **opts)
    with pytest.raises(ConfigurationError, match=match):
        export_mpc_df(c, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()


@needs_cc
@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_a_failed_qp_takes_the_all_soft_recovery_in_the_exported_c(tmp_path):
    """A hard speed band the motor at 1 rad cannot reach at once (-4 <= w <= -3 rad/s): infeasible QPs, the
    all-soft recovery in the Python step and in the exported C on the same steps (status INACCURATE), no
    fallback, u and plan equal."""
    model, _, _, limits, _ = CASES["tanh_motor"]
    exp = Experiment.from_model(str(NATURAL / f"{model}.py"), duration=0.3, limits=limits, command="export")
    exp = replace(exp, scenario=replace(exp.scenario, Np=10))
    sc = exp.make_controller("mpc-df", engine="python").options.soft_constraints[0]
    hard = {"state_constraints": (replace(sc, lo=-4.0, hi=-3.0),), "soft_constraints": ()}
    c = exp.make_controller("mpc-df", engine="python", solver="daqp", **hard)
    res = export_mpc_df(c, tmp_path / "rec", experiment=exp)
    lib = load_library(res)
    cmp = compare_rows(lib, res.recording)
    lib.close()
    tol = float(rows_tolerance(res.data)[0])
    assert c.n_recoveries > 0 and c.n_fallbacks == 0
    assert int(np.sum(cmp.status_C == 1)) == c.n_recoveries and cmp.n_status_mismatches == 0
    assert cmp.max_rel_u <= tol and cmp.max_rel_plan <= tol, (cmp.max_rel_u, cmp.max_rel_plan)
