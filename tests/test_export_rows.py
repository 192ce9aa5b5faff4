"""flatmpc export of MPC-DF's step with QP rows: the exported C replays the Python step's closed loop.

Each case exports one controller with rows (input limits, soft state limits), records the Python
step's closed loop (``engine="python"``, the reference implementation) with its whole plan per step,
builds the exported C (module-scoped) and replays the recording through it with ctypes and through
the exported C test harness: every step's u and plan equal to 1e-9 relative (or the documented
``NU eps cond(Hsoft)``, the soft rows' penalty included), the same status. Cases: the quarter car's
``highway_bump`` as it is, our own drag cart (tests/models_rows/drag_cart.py: force and speed limits
binding, a previewed gust, the hold re-discretized along the plan), the MIMO half car at Np = 10 (slow)
and our two carts, whose soft rows' penalty sets the tolerance. Then the refusals of the configurations
the C step with rows does not take, and the CLI end to end (the nonlinear-map step: test_export_nonlinear.py).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from flatmpc.cgen.render_rows import rows_tolerance, soft_hessian
from flatmpc.controllers.mpc_df.extraction_rows import extract_rows
from flatmpc.errors import ConfigurationError
from flatmpc.experiment import Experiment
from flatmpc.export import (
    RowsLibrary,
    build_program,
    compare,
    compare_rows,
    compiler_or_reason,
    export_mpc_df,
    load_library,
    read_replay,
    run_program,
)

HERE = Path(__file__).parent
CC, WHY = compiler_or_reason()
needs_cc = pytest.mark.skipif(CC is None, reason=f"no C compiler, the exported C cannot be built: {WHY}")
compiled = pytest.mark.compiled  # the Python reference runs on its compiled Functions (tests/conftest.py)

CASES = {
    "highway_bump": ("quarter_car", "highway_bump", {}),
    "drag_cart": (str(HERE / "models_rows" / "drag_cart.py"), None, {}),
    "half_car": ("half_car", None, {"Np": 10, "hold_update_along": "plan"}),
    "two_carts": (str(HERE / "models_rows" / "two_carts.py"), None, {}),
    # one feedback for the horizon at the measured state and the last u (the half car scenario's own choice)
    "half_car_state": ("half_car", None, {"Np": 40}),
    "drag_cart_state": (str(HERE / "models_rows" / "drag_cart.py"), None, {"hold_update_along": "state"}),
}


def _export(case: str, out: Path) -> tuple[object, object]:
    model, scenario, opts = CASES[case]
    exp = Experiment.from_model(model, command="export", **({"scenario": scenario} if scenario else {}))
    c = exp.make_controller("mpc-df", engine="python", solver="daqp", **opts)
    return export_mpc_df(c, out, experiment=exp), c


def _check_replay(case: str, res: object, c: object, lib: RowsLibrary) -> None:
    cmp = compare_rows(lib, res.recording)
    tol = float(rows_tolerance(res.data)[0])
    assert cmp.max_rel_u <= tol, (case, cmp.max_rel_u, cmp.coverage())
    assert cmp.max_rel_plan <= tol, (case, cmp.max_rel_plan, cmp.coverage())
    assert cmp.n_status_mismatches == 0
    # the replay exercised the rows: QP solves every step, re-linearized solves, the hold re-discretized
    assert int(cmp.solves.sum()) == c.n_qp and int(cmp.solves.max()) >= 2
    assert int(cmp.hold_updates.sum()) == c.n_hold_updates > 0, cmp.coverage()
    # the input limits bind somewhere in the run
    lo, hi = np.asarray(c.u_min, dtype=float), np.asarray(c.u_max, dtype=float)
    assert np.any(np.isclose(res.recording.u, lo) | np.isclose(res.recording.u, hi)), case


@needs_cc
@compiled
@pytest.mark.slow  # 12 s: an export's compile
@pytest.mark.parametrize("case", ["highway_bump", "drag_cart"])
def test_the_exported_step_replays_the_python_step(case, tmp_path):
    """One export per case (built once): the ctypes replay, the exported C harness, the bench, a reset."""
    res, c = _export(case, tmp_path / case)
    lib = load_library(res)
    assert isinstance(lib, RowsLibrary)
    _check_replay(case, res, c, lib)
    rec = res.recording
    lib.reset()  # after the whole replay: back to the state of init
    first = [lib.step(rec.x[k], rec.dbar[k], rec.preview[k])[0] for k in range(30)]
    lib.reset()
    again = [lib.step(rec.x[k], rec.dbar[k], rec.preview[k])[0] for k in range(30)]
    assert np.array_equal(np.array(first), np.array(again))
    lib.close()
    tag, tol = res.data.tag, rows_tolerance(res.data)[0]
    if case == "highway_bump":  # well conditioned with its soft rows too: held to 1e-9
        assert tol == "1e-09", rows_tolerance(res.data)
    code, out = run_program(build_program(res.out_dir, tag, "test"), str(res.files["replay"]), tol, tol)
    assert code == 0 and "PASS" in out and "status mismatches 0" in out, out
    code, out = run_program(build_program(res.out_dir, tag, "bench"), str(res.files["replay"]), "2")
    assert code == 0 and re.search(r"all steps +\d+ steps +median [0-9.]+ us", out), out
    with pytest.raises(ConfigurationError, match="double precision only"):
        build_program(res.out_dir, tag, "test", single=True)
    lib = load_library(res)  # a non-finite measurement: the fallback, a finite u within the limits
    lib.step(rec.x[0], rec.dbar[0], rec.preview[0])
    u, _, status, _ = lib.step(np.full_like(rec.x[1], np.nan), rec.dbar[1], rec.preview[1])
    lib.close()
    assert status == 2 and np.all(np.isfinite(u)) and np.all(u >= c.u_min) and np.all(u <= c.u_max), (status, u)
    if case == "highway_bump":
        _check_files_and_docs(res, tmp_path)
        again = extract_rows(c)  # c ran the recording: extracted after its reset, the constructed data again
        assert all(np.array_equal(again.fields[k], v) for k, v in res.data.fields.items())


@needs_cc
@compiled
@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_the_tolerance_is_the_conditioning_of_the_qp_with_its_soft_rows(tmp_path):
    """Two carts with soft speed rows under a heavy L2 penalty: cond(Hs) = 1.2e4, with the soft rows'
    penalty 2.3e7. The replay agrees to about 1e-7 on u (where u sits at its limit 0, absolute), which
    exceeds 10 eps cond(Hs) (the Hessian alone) and is within NU eps cond(Hsoft), the bound of the QP solved."""
    res, _ = _export("two_carts", tmp_path / "tc")
    d = res.data
    nv = d.NU
    eps = np.finfo(float).eps
    cond_hs = np.linalg.cond(d.fields["Hs"].reshape(nv, nv))
    cond_soft = np.linalg.cond(soft_hessian(d))
    assert cond_soft > 100 * cond_hs  # the soft rows' penalty dominates the conditioning
    tol, why = rows_tolerance(d)
    assert float(tol) == pytest.approx(max(1e-9, nv * eps * cond_soft), rel=0.05) and "soft rows" in why
    lib = load_library(res)
    cmp = compare_rows(lib, res.recording)
    lib.close()
    assert cmp.max_rel_u <= float(tol) and cmp.max_rel_plan <= float(tol) and cmp.n_status_mismatches == 0
    assert cmp.max_rel_u > max(1e-9, 10 * eps * cond_hs)  # the Hessian alone does not bound this QP
    code, out = run_program(build_program(res.out_dir, d.tag, "test"), str(res.files["replay"]), tol, tol)
    assert code == 0 and "PASS" in out, out


@needs_cc
@compiled
@pytest.mark.slow  # two exports' compiles: 15-30 s
@pytest.mark.parametrize("moving", [True, False])
def test_a_reference_is_a_run_time_input_or_data(moving, tmp_path):
    """The drag cart to 0.3 m at 1 s (a stepped setpoint: <tag>_set_reference each step from the recording's
    reference, replay version 3) or held at 0.1 m (a constant setpoint: data, no run-time input); u and plan
    equal to the Python step, and a replay that withholds the moving reference does not follow it."""
    from flatmpc.references import Setpoint

    exp = Experiment.from_model(str(HERE / "models_rows" / "drag_cart.py"), command="export")
    ref = Setpoint({"position": [(0.0, 0.0), (1.0, 0.3)]} if moving else {"position": 0.1})
    c = exp.make_controller("mpc-df", engine="python", solver="daqp", reference=ref)
    res = export_mpc_df(c, tmp_path / "ref", experiment=exp)
    rec = res.recording
    assert (rec.ref is not None) == moving and res.data.sizes["n_ref"] == (c.Np * c.nx + c.NU if moving else 0)
    lib = load_library(res)
    cmp = compare_rows(lib, rec)
    tol = rows_tolerance(res.data)[0]
    assert cmp.max_rel_u <= float(tol) and cmp.max_rel_plan <= float(tol) and cmp.n_status_mismatches == 0
    same = compare(lib, rec)  # the documented call takes either library
    assert same.max_rel_u == cmp.max_rel_u and same.max_rel_plan == cmp.max_rel_plan
    if moving:  # the reference input matters: without it the C regulates to the constructed reference
        lib.reset()
        u = np.array([lib.step(rec.x[k], rec.dbar[k], rec.preview[k])[0] for k in range(rec.n_steps)])
        assert np.max(np.abs(u - rec.u)) > 1e-3 * np.max(np.abs(rec.u))
    lib.close()
    code, out = run_program(build_program(res.out_dir, res.data.tag, "test"), str(res.files["replay"]), tol, tol)
    assert code == 0 and "PASS" in out, out


@needs_cc
@compiled
@pytest.mark.slow
def test_the_exported_mimo_half_car_replays_the_python_step(tmp_path):
    res, c = _export("half_car", tmp_path / "hc")
    lib = load_library(res)
    assert res.data.nu == 2 and res.data.sizes["nc"] > 0
    _check_replay("half_car", res, c, lib)
    lib.close()


@needs_cc
@compiled
@pytest.mark.slow  # the half car at Np = 40: a 20 s compile
@pytest.mark.parametrize("case", ["half_car_state", "drag_cart_state"])
def test_the_exported_feedback_at_the_measured_state_replays_the_python_step(case, tmp_path):
    """hold_update_along="state": the kernel without the residual, K at x and the last applied u; the replay
    equal to the Python step to the tolerance, re-discretizations included, and the exported C harness too."""
    res, c = _export(case, tmp_path / case)
    assert res.data.sizes["state_hold"] == 1 and res.data.sizes["fixed_hold"] == 0
    assert not (res.out_dir / "flatmpc_residual.c").exists()
    lib = load_library(res)
    _check_replay(case, res, c, lib)
    lib.close()
    tol = rows_tolerance(res.data)[0]
    code, out = run_program(build_program(res.out_dir, res.data.tag, "test"), str(res.files["replay"]), tol, tol)
    assert code == 0 and "PASS" in out, out


@needs_cc
@compiled
@pytest.mark.slow
def test_infeasible_hard_rows_take_the_all_soft_recovery_in_c(tmp_path):
    """The travel limit as a hard +-3 mm row: the QP is infeasible on most steps of the bump; the exported C
    re-solves with every row soft as the Python controller does (the same statuses and recoveries, no
    fallback). u agrees to 1e-9 on all but the steps whose all-soft QP is ill-conditioned (its 1e6 penalty
    per limit width against the plan's scale): measured 7e-5 relative on 1 of 200 steps."""
    import dataclasses

    exp = Experiment.from_model("quarter_car", scenario="highway_bump", command="export")
    sc = exp.make_controller("mpc-df", engine="python").options.soft_constraints[0]
    hard = {"state_constraints": (dataclasses.replace(sc, lo=-0.003, hi=0.003),), "soft_constraints": ()}
    c = exp.make_controller("mpc-df", engine="python", solver="daqp", **hard)
    res = export_mpc_df(c, tmp_path / "hard", experiment=exp)
    lib = load_library(res)
    cmp = compare_rows(lib, res.recording)
    lib.close()
    assert cmp.n_status_mismatches == 0 and int(np.sum(cmp.status_C == 1)) == c.n_recoveries > 100, cmp.coverage()
    assert int(np.sum(cmp.status_C == 2)) == c.n_fallbacks == 0
    assert np.mean(cmp.rel_u <= 1e-9) >= 0.97 and cmp.max_rel_u <= 1e-3, (cmp.max_rel_u, np.mean(cmp.rel_u <= 1e-9))


def _check_files_and_docs(res: object, tmp_path: Path) -> None:
    """The folder's files, the header's API, no allocation in step, the plans in replay.bin, and the C block
    of docs/export_c.md compiled against this header."""
    import subprocess

    d, tag = res.out_dir, res.data.tag
    for name in (f"{tag}.h", f"{tag}.c", f"{tag}_kernel.c", f"{tag}_casadi.c", "flatmpc_rows_step.c",
                 "flatmpc_force_qp.c", "flatmpc_residual.c", "flatmpc_softqp.c", "flatmpc_condense.c", "daqp/LICENSE",
                 "daqp/daqp.c", "Makefile", "CMakeLists.txt", "LICENSE", "replay.bin", f"test_{tag}.c",
                 f"bench_{tag}.c"):
        assert (d / name).is_file(), name
    assert "MIT" in (d / "daqp" / "LICENSE").read_text()
    h = (d / f"{tag}.h").read_text()
    for fn in ("_init(", "_step(", "_reset(", "_free(", "_last_plan("):
        assert f"{tag}{fn}" in h
    assert f"#define {tag.upper()}_NP 20\n" in h and f"#define {tag.upper()}_NU 1\n" in h
    body = _function_body((d / f"{tag}.c").read_text(), f"int {tag}_step(")
    assert "alloc" not in body and "free(" not in body
    rec = read_replay(res.files["replay"])
    assert rec.plan is not None and rec.plan.shape == (rec.n_steps, 20)
    doc = HERE.parent / "docs" / "export_c.md"
    if not doc.is_file():  # the sdist ships no docs/
        return
    blocks = [b for b in re.findall(r"```c\n(.*?)```", doc.read_text(), flags=re.DOTALL)
              if f'#include "{tag}.h"' in b]
    assert blocks, "docs/export_c.md has no C block including highway_bump's header"
    for i, block in enumerate(blocks):
        src = tmp_path / f"snippet_{i}.c"
        src.write_text(block)
        out = subprocess.run([*CC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-I", str(d), "-c", str(src),
                              "-o", str(tmp_path / f"snippet_{i}.o")], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr


def _function_body(src: str, head: str) -> str:
    i = src.index(head)
    j = src.index("\n}\n", i)
    return src[i:j]


@pytest.mark.parametrize(("model", "opts", "match", "fix"), [
    ("quarter_car", {"solver": "osqp"}, "solver 'osqp'", "--set solver=daqp"),
    ("quarter_car", {"hold_update_tol": None}, "hold not re-discretized", "--set hold_update_tol=0.05"),
    ("quarter_car", {"hold_update_tol": None, "prediction_hold": "v"}, "prediction_hold='v'",
     "--set prediction_hold=u --set hold_update_tol=0.05"),
])
def test_unsupported_rows_configurations_say_what_and_what_to_do(tmp_path, model, opts, match, fix):
    exp = Experiment.from_model(model, command="export", scenario="highway_bump")
    c = exp.make_controller("mpc-df", engine="python", **{"solver": "daqp", **opts})
    with pytest.raises(ConfigurationError, match=match) as e:
        export_mpc_df(c, tmp_path / "out", experiment=exp)
    assert "QP rows" in str(e.value) and fix in str(e.value), str(e.value)
    assert not (tmp_path / "out").exists()


@needs_cc
@compiled
@pytest.mark.slow
def test_cli_exports_highway_bump_end_to_end(tmp_path, capsys):
    from flatmpc.cli import main

    out = tmp_path / "hb"
    assert main(["export", "quarter_car", "--scenario", "highway_bump", "--out", str(out), "--check"]) == 0
    text = capsys.readouterr().out
    assert "PASS" in text and "daqp/ (" in text and "ctypes replay" in text


@needs_cc
@compiled
@pytest.mark.slow  # an export's compile and its check
def test_cli_exports_a_setpoint_given_on_the_command_line(tmp_path, capsys):
    """export --setpoint as simulate's: the exported step tracks it (a stepped setpoint: a run-time input of the
    replay) and --check replays the Python controller on it."""
    from flatmpc.cli import main

    out = tmp_path / "sp"
    assert main(["export", str(HERE / "models_rows" / "drag_cart.py"), "--out", str(out),
                 "--setpoint", "position=0@0,0.3@1", "--check"]) == 0
    text = capsys.readouterr().out
    assert "PASS" in text
    rec = read_replay(next(out.glob("*.bin")))
    assert rec.ref is not None and np.ptp(rec.ref[:, 0]) > 0.2  # the step to 0.3 m is in the recording
    assert main(["export", str(HERE / "models_rows" / "drag_cart.py"), "--out", str(tmp_path / "bad"),
                 "--setpoint", "nope=1"]) == 2
