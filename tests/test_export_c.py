"""flatmpc export: the exported C controller replays the Python MPC-DF's closed loop.

Each case exports one controller, records the Python controller's closed-loop run over the
model's scenario (QP backend DAQP, an exact active-set solver), builds the C library once
(module-scoped) and replays the recorded inputs through it with ctypes and through the C test
harness. Cases: the paper scenario (quarter car, linear state map; unconstrained, and with a v
box that binds), the quarter car with preview, flexible_joint (nonlinear state map; the
scenario's bound binds at the start, and without bounds), and a system of our own (nonlinear
state map with the disturbance in it, preview, started away from x = 0, bound binding).
Everything needing a compiler skips with the reason when there is none.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import flatmpc
from flatmpc.export import (
    build_program,
    compare,
    compiler_or_reason,
    export_mpc_df,
    load_library,
    read_replay,
    run_program,
    write_replay,
)
from flatmpc.export.cgen import SINGLE_TOL_U

CC, WHY = compiler_or_reason()
needs_cc = pytest.mark.skipif(CC is None, reason=f"no C compiler, the exported C cannot be built: {WHY}")

OWN_MODEL = '''
"""Test system: x1' = x2 + a x1^2 + d, x2' = -c x2 + b u, flat output x1 (nonlinear state map)."""
import casadi as ca
from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal

def build() -> FlatSystem:
    x1, x2, u, d = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u"), ca.SX.sym("d")
    a, c, b = ca.SX.sym("a"), ca.SX.sym("c"), ca.SX.sym("b")
    return FlatSystem(
        name="quadratic_chain",
        states=[Signal(x1, "m", range=(-1.0, 1.0)), Signal(x2, "m/s", range=(-3.0, 3.0))],
        inputs=[Signal(u, "N", range=(-10.0, 10.0))],
        disturbances=[Signal(d, "m/s", range=(-0.2, 0.2))],
        parameters=[Parameter(a, 0.8, "1/(m s)"), Parameter(c, 1.5, "1/s"), Parameter(b, 2.0, "m/(N s^2)")],
        dynamics=[x2 + a * x1**2 + d, -c * x2 + b * u],
        flat_output=[x1],
        output_names=["y"],
    )

def scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"x1": 100.0, "x2": 1.0}, R=1e-2),
        v_bounds=(-3.0, 3.0), Ts=0.01, Np=8, duration=3.0,
        x0={"x1": 0.7, "x2": -0.2},
        road="bump",
    )
'''

# case: (model, controller, overrides, whether the v box binds somewhere in the run)
CASES = {
    "paper": ("quarter_car", "mpc-df", {}, False),
    "paper_box": ("quarter_car", "mpc-df", {"v_min": -1e-3, "v_max": 1e-3}, True),
    "preview_box": ("quarter_car", "mpc-df-preview", {"v_min": -1.0, "v_max": 1.0}, True),
    "flexible_joint": ("flexible_joint", "mpc-df", {}, True),
    "flexible_joint_free": ("flexible_joint", "mpc-df", {"v_min": -math.inf, "v_max": math.inf}, False),
    "own": ("own", "mpc-df-preview", {}, True),
    # linear state map, decoupling that varies with x: the step function carries the guard's
    # screens, which the C does not export (regression: KeyError 'screen')
    "two_link_arm": ("two_link_arm", "mpc-df", {}, True),
}
ACTIVE = [k for k, c in CASES.items() if c[3]]


@pytest.fixture(scope="module")
def own_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("model") / "quadratic_chain.py"
    p.write_text(OWN_MODEL)
    return p


@pytest.fixture(scope="module")
def exports(tmp_path_factory: pytest.TempPathFactory, own_model: Path):
    """case -> (ExportResult, SimulationResult); each exported and recorded once per module."""
    cache: dict[str, tuple] = {}

    def get(case: str):
        if case not in cache:
            model, name, over, _ = CASES[case]
            exp = flatmpc.Experiment.from_model(own_model if model == "own" else model)
            ctrl = exp.make_controller(name, solver="daqp", **over)
            res = export_mpc_df(ctrl, tmp_path_factory.mktemp(case), experiment=exp)
            cache[case] = (res, ctrl)
        return cache[case]

    return get


@pytest.fixture(scope="module")
def replays(exports):
    """case -> ReplayComparison of the ctypes-loaded double-precision library (built once)."""
    cache: dict[str, object] = {}

    def get(case: str):
        if case not in cache:
            res, _ = exports(case)
            cache[case] = compare(load_library(res), res.recording)
        return cache[case]

    return get


@needs_cc
@pytest.mark.parametrize("case", list(CASES))
def test_exported_inputs_equal_python_controller(case, exports, replays):
    res, _ = exports(case)
    cmp = replays(case)
    rec = res.recording
    assert rec.n_steps == res.simulation.n_steps and rec.n_steps > 100
    assert cmp.max_abs_du <= 1e-9, f"max |u_C - u_py| = {cmp.max_abs_du:.3g} [unit of u]"
    assert cmp.max_rel_dv <= 1e-9, f"max |v_C - v_py| / max(v_scale, |v_py|) = {cmp.max_rel_dv:.3g}"
    np.testing.assert_array_equal(cmp.status_C, cmp.status_py)


@needs_cc
@pytest.mark.parametrize("case", list(CASES))
def test_box_activity_is_as_the_case_says(case, exports, replays):
    """The "active" cases do exercise the QP with bounds at the optimum; the free ones do not."""
    res, ctrl = exports(case)
    cmp = replays(case)
    rec = res.recording
    vmax = np.max(np.abs(res.data.v_hi[: res.data.nu]))
    # steps with a v at the bound (any input: n_qp_steps counts steps, also for nu > 1)
    on = np.abs(np.asarray(rec.v).reshape(rec.n_steps, -1)) >= vmax * (1 - 1e-12)
    at_bound = int(np.sum(np.any(on, axis=1))) if np.isfinite(vmax) else 0
    if CASES[case][3]:
        assert at_bound > 0 and cmp.n_qp_steps >= at_bound
    else:
        assert at_bound == 0
    if res.data.linear and not CASES[case][3]:
        assert cmp.n_qp_steps == 0 and ctrl.n_unconstrained == rec.n_steps
    assert np.all(cmp.qp_iterations <= res.data.max_iter)


@needs_cc
@pytest.mark.parametrize("case", ["paper_box", "flexible_joint", "own"])
def test_c_harness_double_and_single(case, exports):
    res, _ = exports(case)
    tag = res.tag
    code, out = run_program(build_program(res.out_dir, tag, "test"), str(res.files["replay"]), "1e-9", "1e-9")
    assert code == 0 and "PASS" in out, out
    code, out = run_program(build_program(res.out_dir, tag, "test", single=True), str(res.files["replay"]),
                            SINGLE_TOL_U, "-1")
    assert code == 0 and "single precision" in out, out
    err_u = float(re.search(r"max \|u - u_py\| / max\(1, \|u_py\|\) = (\S+)", out).group(1))
    assert 0.0 < err_u <= float(SINGLE_TOL_U)  # a float build differs from double, within the tolerance


@needs_cc
def test_c_harness_detects_a_mismatch(exports, tmp_path):
    res, _ = exports("paper_box")
    rec = res.recording
    k = rec.n_steps // 2
    bad_u = rec.u.copy()
    bad_u[k] += 1e-6 * max(1.0, abs(bad_u[k, 0]))
    bad = write_replay(tmp_path / "bad.bin", type(rec)(rec.x, rec.dbar, rec.preview, bad_u, rec.v, rec.status))
    assert read_replay(bad).u[k, 0] == bad_u[k, 0]
    exe = build_program(res.out_dir, res.tag, "test")
    code, out = run_program(exe, str(bad), "1e-9", "1e-9")
    assert code == 1 and "FAIL" in out and f"(step {k})" in out, out


@needs_cc
@pytest.mark.parametrize("case", ["paper", "paper_box", "flexible_joint"])
def test_c_bench_reports_median_p99_max(case, exports, replays):
    res, _ = exports(case)
    cmp = replays(case)
    code, out = run_program(build_program(res.out_dir, res.tag, "bench"), str(res.files["replay"]), "2")
    assert code == 0, out
    m = re.search(r"all steps\s+(\d+) steps\s+median (\S+) us\s+p99 (\S+) us\s+max (\S+) us", out)
    assert m, out
    n, med, p99, mx = int(m.group(1)), float(m.group(2)), float(m.group(3)), float(m.group(4))
    assert n == 2 * res.recording.n_steps and 0 < med <= p99 <= mx
    qp = re.search(r"QP\s+(\d+) steps", out)
    assert int(qp.group(1)) == 2 * cmp.n_qp_steps  # the bench took the same paths as the replay
    seen = int(re.search(r"largest seen (\d+)", out).group(1))
    assert seen == max(int(cmp.qp_iterations.max()), 0)


@needs_cc
def test_library_needs_nothing_but_libm(exports, replays):
    """The library's objects reference nothing outside libm, except the block copies (memmove,
    memcpy, memset) that GCC and Clang emit for plain loops and require even of freestanding
    targets; no malloc, no stdio."""
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("nm (binutils) not found; cannot list undefined symbols")
    res, _ = exports("flexible_joint")
    replays("flexible_joint")  # builds the objects
    objs = sorted((res.out_dir / "obj-f64").glob("*.o"))
    assert len(objs) == 3
    undefined: set[str] = set()
    for obj in objs:
        out = subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True, check=True).stdout
        undefined |= {line.split()[-1] for line in out.splitlines() if line.strip()}
    libm = {"sin", "cos", "sincos", "tan", "sqrt", "fabs", "exp", "log", "pow", "atan", "atan2", "asin", "acos",
            "sinh", "cosh", "tanh", "floor", "ceil", "fmin", "fmax", "erf", "copysign", "fmod"}
    compiler_emitted = {"memmove", "memcpy", "memset"}
    own = {f"{res.tag}_cas_lin", f"{res.tag}_cas_input_map", "flatmpc_boxqp_solve", "_GLOBAL_OFFSET_TABLE_"}
    assert undefined - libm - compiler_emitted - own == set(), undefined
    for src in (res.files["controller"], res.files["casadi"], res.files["qp"]):
        includes = set(re.findall(r"#include\s*<([^>]+)>", src.read_text()))
        assert includes <= {"math.h"}, (src.name, includes)


@needs_cc
def test_makefile_builds_and_tests(exports):
    make = shutil.which("make")
    if make is None:
        pytest.skip("make not found; the Makefile cannot be exercised (build_program covers the sources)")
    res, _ = exports("paper_box")
    env_cc = " ".join(CC)
    out = subprocess.run([make, "-C", str(res.out_dir), f"CC={env_cc}", "test", "single", "shared"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.count("PASS") == 2
    assert (res.out_dir / f"lib{res.tag}.a").is_file() and (res.out_dir / f"lib{res.tag}_f32.a").is_file()


@needs_cc
@pytest.mark.parametrize("case", ["paper_box", "flexible_joint"])
def test_non_finite_measurement_falls_back_like_python(case, exports):
    """After the same history, a NaN state gives the same fallback (status and u) in C and Python:
    u = 0 on the linear path, the last applied u on the general path (the controller's rule)."""
    res, ctrl = exports(case)
    lib = load_library(res)
    rec = res.recording
    n = 50
    ctrl.reset()
    for k in range(n):
        ctrl.step(k * 0.005, rec.x[k], rec.dbar[k], np.zeros((0, rec.dbar.shape[1])))  # no-preview cases
        lib.step(rec.x[k], rec.dbar[k], rec.preview[k])
    x = rec.x[n].copy()
    x[1] = np.nan
    u_py = np.array(ctrl.step(n * 0.005, x, rec.dbar[n], np.zeros((0, rec.dbar.shape[1]))), dtype=float)
    u_c, v_c, status, _ = lib.step(x, rec.dbar[n], rec.preview[n])
    assert int(ctrl.last_status) == status == 2
    np.testing.assert_allclose(u_c, u_py, rtol=0, atol=1e-9)  # 0 or the last applied u, as Python's path does
    # the shifted plan after 50 solves in C and in Python: equal to rounding (1.5e-12 measured on flexible_joint)
    np.testing.assert_allclose(v_c, ctrl.last_v, rtol=1e-10, atol=0)


@needs_cc
@pytest.mark.slow  # cmake and a build: about 10 s
def test_cmake_project_builds_and_its_replay_test_passes(exports, tmp_path):
    cmake, ctest = shutil.which("cmake"), shutil.which("ctest")
    if cmake is None or ctest is None:
        pytest.skip("cmake/ctest not found; the CMakeLists cannot be exercised")
    res, _ = exports("flexible_joint")
    for single in ("OFF", "ON"):
        b = tmp_path / f"build_{single}"
        for cmd in ([cmake, "-S", str(res.out_dir), "-B", str(b), f"-DFLATMPC_SINGLE={single}",
                     f"-DCMAKE_C_COMPILER={CC[0]}"], [cmake, "--build", str(b)], [ctest, "--test-dir", str(b), "-V"]):
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
            assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        assert "PASS" in out.stdout and ("single" if single == "ON" else "double") + " precision" in out.stdout
