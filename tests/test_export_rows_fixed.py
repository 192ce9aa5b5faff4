"""flatmpc export of MPC-DF's step with QP rows for a constant within-sample feedback (a linear plant).

The exported kernel is the C step with rows built with its fixed-hold flag (no feedback along the plan, no
re-discretization, no residual: flatmpc/cgen/rows_step.py); it replays the Python step's closed loop (every
step's u and whole plan to 1e-9 relative, or the documented ``NU eps cond(Hsoft)``; the same status), through
ctypes and through the exported C test harness. Cases: our two-mass spring chain (tests/models_rows/
spring_chain.py: the force limit binding, a soft travel limit, a previewed push) and the MIMO thermal zones in
kelvin (tests/models_rows/thermal_zones.py: both heaters' [0, Pmax] binding, no disturbance); the spring chain
under the paper disturbance model too (dbar held over the horizon); two spring-coupled carts (tests/models_rows/
linear_carts.py: MIMO, both motors' limits binding, a previewed gust, soft speed limits); the CLI end to end.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.cgen.render_rows import rows_tolerance
from flatmpc.experiment import Experiment
from flatmpc.export import (
    RowsLibrary,
    build_program,
    compare_rows,
    compiler_or_reason,
    export_mpc_df,
    load_library,
    run_program,
)

HERE = Path(__file__).parent
CC, WHY = compiler_or_reason()
needs_cc = pytest.mark.skipif(CC is None, reason=f"no C compiler, the exported C cannot be built: {WHY}")
compiled = pytest.mark.compiled  # the Python reference runs on its compiled Functions (tests/conftest.py)

CASES = {"spring_chain": str(HERE / "models_rows" / "spring_chain.py"),
         "thermal_zones": str(HERE / "models_rows" / "thermal_zones.py"),
         "linear_carts": str(HERE / "models_rows" / "linear_carts.py")}


@needs_cc
@compiled
@pytest.mark.parametrize(("case", "opts"), [
    pytest.param("spring_chain", {}, marks=pytest.mark.slow),  # 7-19 s: an export's compile
    pytest.param("spring_chain", {"disturbance_model": "paper"}, marks=pytest.mark.slow),
    pytest.param("thermal_zones", {}, marks=pytest.mark.slow),
    pytest.param("linear_carts", {}, marks=pytest.mark.slow),
])
def test_the_exported_fixed_hold_step_replays_the_python_step(case, opts, tmp_path):
    """Under the paper disturbance model the exported step holds dbar over the horizon itself (no preview input)."""
    exp = Experiment.from_model(CASES[case], command="export")
    c = exp.make_controller("mpc-df", engine="python", solver="daqp", **opts)
    res = export_mpc_df(c, tmp_path / case, experiment=exp)
    d = res.data
    assert d.sizes["fixed_hold"] == 1 and set(d.functions) == {"umap", "alpha"}
    assert d.preview == bool(c.preview_model and c.n_dbar)
    kernel = res.files["kernel"].read_text()
    assert "FLATMPC_RS_FIXED_HOLD" in kernel and "flatmpc_residual.c" not in kernel
    assert not (res.out_dir / "flatmpc_residual.c").exists()
    lib = load_library(res)
    assert isinstance(lib, RowsLibrary)
    cmp = compare_rows(lib, res.recording)
    lib.close()
    tol = rows_tolerance(d)[0]
    assert cmp.max_rel_u <= float(tol) and cmp.max_rel_plan <= float(tol), (cmp.max_rel_u, cmp.max_rel_plan, tol)
    assert cmp.n_status_mismatches == 0 and int(cmp.solves.sum()) == c.n_qp >= 100
    assert int(cmp.hold_updates.sum()) == 0
    lo, hi = np.asarray(c.u_min, dtype=float), np.asarray(c.u_max, dtype=float)
    u = res.recording.u
    assert np.all(np.sum(np.isclose(u, lo) | np.isclose(u, hi), axis=0) >= 2)  # every limited input binds
    code, out = run_program(build_program(res.out_dir, d.tag, "test"), str(res.files["replay"]), tol, tol)
    assert code == 0 and "PASS" in out and "status mismatches 0" in out, out
    rec = res.recording
    lib = load_library(res)  # a non-finite measurement: the fallback, a finite u within the limits
    lib.step(rec.x[0], rec.dbar[0], rec.preview[0])
    u1, _, status, _ = lib.step(np.full_like(rec.x[1], np.nan), rec.dbar[1], rec.preview[1])
    lib.close()
    assert status == 2 and np.all(np.isfinite(u1)) and np.all(u1 >= lo) and np.all(u1 <= hi), (status, u1)


@needs_cc
@compiled
@pytest.mark.slow  # an export's compile through the CLI
def test_cli_exports_a_linear_plant_with_input_limits(tmp_path, capsys):
    from flatmpc.cli import main

    out = tmp_path / "chain"
    assert main(["export", CASES["spring_chain"], "--out", str(out), "--check"]) == 0
    text = capsys.readouterr().out
    assert "PASS" in text, text
