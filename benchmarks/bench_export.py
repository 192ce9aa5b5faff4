"""Step time of the exported C controller (``flatmpc export``), timed in C over a recorded run.

Per case: export the MPC-DF controller, record the Python controller's closed loop over the
model's scenario (QP backend DAQP), check that the C library replays it (max |u_C - u_py| and
max |v_C - v_py| / v_scale <= 1e-9, every status equal; a case that fails the check is reported
as FAILED and the script exits 1), then run the C ``bench`` program (each ``step`` timed alone
with ``clock_gettime``, ``--repeats`` passes over the recording): median, p99 and max over all
steps, over the unconstrained-path steps and over the QP steps, and the largest QP iteration
count. Targets (this machine): quarter car unconstrained median <= 0.3 us, quarter car
with the box active median of the QP steps <= 1.5 us, flexible_joint median <= 2 us.

QP solver choice: on the QPs of the same run (``controller.qp_problem()`` after each QP step),
DAQP one-shot (``daqp.solve``: its own C timers ``setup_time + solve_time``, which a new Hessian
per step needs, and ``iterations``) and, for a constant Hessian, warm (one setup, then
``update(f)`` + ``solve`` keeping the active set: ``solve_time``), beside the
exported box-QP solver's iterations and the C step time of the QP steps; and the solver's
worst-case iteration count on random QPs of the same Hessian and box (:func:`_stress`), checked
against the KKT conditions. With ``--daqp-src`` (DAQP's C sources from its PyPI sdist) DAQP and
the exported solver are also timed in C on the recorded QPs, and their solutions compared.

With QP rows (:data:`ROWS_CASES`: the quarter car's ``highway_bump`` as it is, actuator limits and a
soft travel limit; our maglev with its nonlinear state map, the nonlinear-map step): the export of the
C step with rows, the replay of the Python step's closed loop (``engine="python"``: u and the whole plan
per step, :func:`flatmpc.export.compare_rows`, <= 1e-9 or the export's conditioning bound), and its C
bench: median, p99, max over all steps, over the steps that keep the hold and those that re-discretize
it and re-condense, and the kernel's own per-phase profile (medians; none for the nonlinear-map
kernel). Targets: highway_bump median <= 5 us, the maglev <= 25 us.

    python benchmarks/bench_export.py [--repeats 50] [--out benchmarks/results] [--rows-only]
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from flatmpc.bench.machine import machine_info
from flatmpc.cgen.render_rows import rows_tolerance
from flatmpc.experiment import Experiment
from flatmpc.export import (
    build_program,
    compare,
    compare_rows,
    export_mpc_df,
    load_library,
    record,
    run_program,
    write_replay,
)

CASES = (
    # name, model, controller, overrides, target statistic, target [us]
    ("quarter_car paper, unconstrained", "quarter_car", "mpc-df", {}, "all", 0.3),
    ("quarter_car paper, box v in [-1e-3, 1e-3] active", "quarter_car", "mpc-df",
     {"v_min": -1e-3, "v_max": 1e-3}, "QP", 1.5),
    ("flexible_joint scenario (box active at the start)", "flexible_joint", "mpc-df", {}, "all", 2.0),
)


NATURAL = Path(__file__).resolve().parent.parent / "tests" / "natural_models"
ROWS_CASES = (
    # name, model, scenario, controller, overrides, target statistic, target [us]
    ("quarter_car highway_bump (input limits, soft travel limit), Np = 20", "quarter_car", "highway_bump", "mpc-df",
     {}, "all steps", 5.0),
    # the issue's target of a nonlinear-map step with binding input limits (the controller's C step, the same kernel)
    ("maglev coil_start (nonlinear state map, u in [0, 15] V binding), Np = 10", str(NATURAL / "maglev.py"),
     "coil_start", "mpc-df", {"Np": 10, "u_max": 15.0}, "all steps", 25.0),
)


class _QPCapture:
    """Delegates to a controller; keeps the scaled QP (Hs, gs, lbs, ubs) of every QP step."""

    def __init__(self, ctrl) -> None:
        self._c, self.qps = ctrl, []

    def __getattr__(self, a):
        return getattr(self._c, a)

    def reset(self) -> None:
        self.qps.clear()
        self._c.reset()

    def step(self, t, x, dbar, preview):
        n = self._c.n_qp
        u = self._c.step(t, x, dbar, preview)
        if self._c.n_qp > n:
            p = self._c.qp_problem()
            self.qps.append((p.H.copy(), p.g.copy(), p.lb.copy(), p.ub.copy()))
        return u


def _daqp(qps: list) -> dict:
    """DAQP on the recorded QPs: one-shot (setup + solve per QP, as a new Hessian needs) and, when
    the Hessian is constant, warm (one setup, then ``update(f)`` + ``solve`` keeping the active set,
    as the Python controller runs it); DAQP's own C timers and iteration counts."""
    import daqp

    if not qps:
        return {"n": 0}
    one_it, one_t, flags = [], [], []
    for H, g, lb, ub in qps:
        n = g.size
        bu, bl = np.clip(ub, -1e30, 1e30), np.clip(lb, -1e30, 1e30)
        _, _, flag, info = daqp.solve(H, g, np.zeros((0, n)), bu, bl, np.zeros(n, dtype=np.int32))
        one_it.append(info["iterations"])
        one_t.append((info["solve_time"] + info["setup_time"]) * 1e6)
        flags.append(flag)
    out = {"n": len(qps), "iterations_max": int(max(one_it)), "iterations_median": float(np.median(one_it)),
           "setup_plus_solve_median_us": float(np.median(one_t)),
           "setup_plus_solve_p99_us": float(np.percentile(one_t, 99)), "setup_plus_solve_max_us": float(max(one_t))}
    H0 = qps[0][0]
    if all(np.array_equal(q[0], H0) for q in qps):
        n = H0.shape[0]
        m = daqp.Model()
        bu, bl = np.clip(qps[0][3], -1e30, 1e30), np.clip(qps[0][2], -1e30, 1e30)
        m.setup(H0, qps[0][1].copy(), np.zeros((0, n)), bu, bl, np.zeros(n, dtype=np.int32))
        w_it, w_t = [], []
        for _, g, _, _ in qps:
            m.update(f=g.copy())
            _, _, flag, info = m.solve()
            w_it.append(info["iterations"])
            w_t.append(info["solve_time"] * 1e6)
            flags.append(flag)
        out.update({"warm_iterations_max": int(max(w_it)), "warm_solve_median_us": float(np.median(w_t)),
                    "warm_solve_p99_us": float(np.percentile(w_t, 99))})
    out["all_solved"] = bool(all(f in (1, 2) for f in flags))
    return out


_DAQP_HARNESS = r"""
/* DAQP (C, from its sources) and flatmpc_boxqp on the same recorded QPs; bench_export.py writes qps.bin:
 * float64 header n, count, constant_H; per QP H (n*n), g, lb, ub. */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "api.h"
#include "utils.h"
#include "flatmpc_boxqp.h"
static double now(void) {
  struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec * 1e6 + t.tv_nsec * 1e-3;
}
static int cmp(const void* a, const void* b) {
  double x = *(const double*)a, y = *(const double*)b; return (x > y) - (x < y);
}
static void rep(const char* what, double* t, int c, int it) {
  qsort(t, c, sizeof(double), cmp);
  printf("%s: median %.3f us p99 %.3f us max_iterations %d\n", what, t[c / 2], t[(int)(0.99 * (c - 1))], it);
}
int main(int argc, char** argv) {
  double hd[3], x[64], lam[64], xs[64], xu[64], L[4096], gr[64], st[64], lo[64], hi[64];
  int fi[64], sense[64], reps = atoi(argv[2]), n, nq, constH, stride, k, r, i, it, c = 0, differ = 0;
  int m[4] = {0, 0, 0, 0};
  signed char fx[64];
  flatmpc_boxqp_work w = {L, gr, st, fi, fx};
  FILE* f = fopen(argv[1], "rb");
  if (!f || fread(hd, 8, 3, f) != 3) return 2;
  n = (int)hd[0]; nq = (int)hd[1]; constH = (int)hd[2]; stride = n * n + 3 * n;
  double* D = malloc(sizeof(double) * stride * nq);
  double* t[4];
  if (fread(D, 8, (size_t)stride * nq, f) != (size_t)stride * nq) return 2;
  fclose(f);
  for (i = 0; i < 4; ++i) t[i] = malloc(sizeof(double) * nq * reps);
  for (i = 0; i < n; ++i) { lo[i] = -INFINITY; hi[i] = INFINITY; }
  DAQPSettings s; daqp_default_settings(&s); s.primal_tol = 1e-9; s.iter_limit = 1000;
  DAQPResult res; res.x = x; res.lam = lam;
  for (r = 0; r < reps; ++r) for (k = 0; k < nq; ++k, ++c) {
    double *q = D + (size_t)k * stride, a, b, dmax = 0;
    DAQPProblem qp = {n, n, n, q, q + n * n, NULL, q + n * n + 2 * n, q + n * n + n, sense, NULL, 0, 0};
    for (i = 0; i < n; ++i) sense[i] = 0;
    a = now(); daqp_quadprog(&res, &qp, &s); b = now(); t[0][c] = b - a; if (res.iter > m[0]) m[0] = res.iter;
    for (i = 0; i < n; ++i) xs[i] = 0;
    a = now();
    flatmpc_boxqp_solve(n, q, q + n * n, q + n * n + n, q + n * n + 2 * n, xs, 1000, 1e-12, &w, &it);
    b = now();
    t[1][c] = b - a; if (it > m[1]) m[1] = it;
    for (i = 0; i < n; ++i) { double d = fabs(xs[i] - x[i]); if (d > dmax) dmax = d; }
    if (r == 0 && (dmax > 1e-9 || res.exitflag < 1)) differ++;
    for (i = 0; i < n; ++i) xu[i] = 0;
    flatmpc_boxqp_solve(n, q, q + n * n, lo, hi, xu, 1000, 1e-12, &w, &it); /* unconstrained minimizer, untimed */
    a = now();
    flatmpc_boxqp_solve(n, q, q + n * n, q + n * n + n, q + n * n + 2 * n, xu, 1000, 1e-12, &w, &it);
    b = now();
    t[2][c] = b - a; if (it > m[2]) m[2] = it;
  }
  rep("daqp_one_shot", t[0], c, m[0]);
  rep("boxqp_from_zero", t[1], c, m[1]);
  rep("boxqp_from_clipped_unconstrained", t[2], c, m[2]);
  if (constH) {
    int c3 = 0;
    for (r = 0; r < reps; ++r) {
      DAQPWorkspace work = {0}; double stime;
      DAQPProblem qp = {n, n, n, D, D + n * n, NULL, D + n * n + 2 * n, D + n * n + n, sense, NULL, 0, 0};
      for (i = 0; i < n; ++i) sense[i] = 0;
      allocate_daqp_settings(&work); *work.settings = s;
      if (setup_daqp(&qp, &work, &stime) < 0) return 3;
      for (k = 0; k < nq; ++k, ++c3) {
        double *q = D + (size_t)k * stride, a, b;
        a = now(); qp.f = q + n * n; daqp_update_ldp(DAQP_UPDATE_v, &work, &qp); daqp_solve(&res, &work); b = now();
        t[3][c3] = b - a; if (res.iter > m[3]) m[3] = res.iter;
      }
      free_daqp_ldp(&work); free_daqp_workspace(&work);
    }
    rep("daqp_warm", t[3], c3, m[3]);
  }
  printf("differing_from_daqp %d of %d\n", differ, nq);
  return 0;
}
"""


def _daqp_c(qps: list, daqp_src: Path, work: Path, repeats: int) -> dict:
    """DAQP built from its C sources (``daqp_src`` = the ``csrc`` folder of the PyPI sdist) and the
    exported ``flatmpc_boxqp`` timed in C on the same QPs (:data:`_DAQP_HARNESS`)."""
    from flatmpc.export.build import compiler_or_reason
    from flatmpc.export.cgen import TEMPLATES

    if not qps:
        return {}
    cc, why = compiler_or_reason()
    if cc is None:
        return {"skipped": why}
    n = qps[0][1].size
    const_h = all(np.array_equal(q[0], qps[0][0]) for q in qps)
    rows = [np.array([n, len(qps), float(const_h)])] + [np.concatenate([q[0].reshape(-1), q[1], q[2], q[3]])
                                                        for q in qps]
    np.concatenate(rows).astype("<f8").tofile(work / "qps.bin")
    (work / "daqp_time.c").write_text(_DAQP_HARNESS)
    exe = work / "daqp_time"
    srcs = sorted(str(p) for p in (daqp_src / "src").glob("*.c"))
    subprocess.run([*cc, "-O2", "-I", str(daqp_src / "include"), "-I", str(TEMPLATES), "-o", str(exe),
                    str(work / "daqp_time.c"), *srcs, str(TEMPLATES / "flatmpc_boxqp.c"), "-lm"], check=True)
    out = subprocess.run([str(exe), str(work / "qps.bin"), str(repeats)], capture_output=True, text=True,
                         check=True).stdout
    res: dict = {}
    for m in re.finditer(r"(\w+): median (\S+) us p99 (\S+) us max_iterations (\d+)", out):
        res[m.group(1)] = {"median_us": float(m.group(2)), "p99_us": float(m.group(3)),
                           "max_iterations": int(m.group(4))}
    res["differing_from_daqp"] = int(re.search(r"differing_from_daqp (\d+)", out).group(1))
    return res


class _Work(ctypes.Structure):
    _fields_ = [("L", ctypes.c_void_p), ("grad", ctypes.c_void_p), ("step", ctypes.c_void_p),
                ("free_idx", ctypes.c_void_p), ("fixed", ctypes.c_void_p)]


def _stress(so: Path, Hs: np.ndarray, lbs: np.ndarray, ubs: np.ndarray, n_samples: int, seed: int = 0) -> dict:
    """Worst-case iterations of the exported box-QP solver (``flatmpc_boxqp_solve`` of the built
    library) on random linear terms: the unconstrained minimizer ``-Hs^-1 g`` drawn with a
    log-uniform scale of 0.1 to 100 times the box, started from it clipped (the linear path) and
    from 0 (a cold start). Correctness check: every result must satisfy the KKT conditions of the
    box QP to 1e-9 (projected gradient), else the case reports it."""
    lib = ctypes.CDLL(str(so))
    fn = lib.flatmpc_boxqp_solve
    dp = ctypes.POINTER(ctypes.c_double)
    fn.argtypes = [ctypes.c_int, dp, dp, dp, dp, dp, ctypes.c_int, ctypes.c_double, ctypes.POINTER(_Work),
                   ctypes.POINTER(ctypes.c_int)]
    n = Hs.shape[0]
    H = np.asfortranarray(Hs)
    L, grad, step = np.zeros(n * n), np.zeros(n), np.zeros(n)
    free_idx, fixed = np.zeros(n, dtype=np.intc), np.zeros(n, dtype=np.int8)
    w = _Work(*(a.ctypes.data for a in (L, grad, step, free_idx, fixed)))
    lb, ub = np.ascontiguousarray(lbs, dtype=float), np.ascontiguousarray(ubs, dtype=float)
    width = np.where(np.isfinite(ub - lb), 0.5 * (ub - lb), 1.0)
    rng = np.random.default_rng(seed)
    it = ctypes.c_int()
    worst = {"clipped": 0, "zero": 0}
    kkt = 0.0
    for _ in range(n_samples):
        xu = rng.normal(size=n) * width * 10 ** rng.uniform(-1, 2)
        g = -H @ xu
        for start in ("clipped", "zero"):
            x = np.clip(xu, lb, ub) if start == "clipped" else np.zeros(n)
            rc = fn(n, H.ctypes.data_as(dp), g.ctypes.data_as(dp), lb.ctypes.data_as(dp), ub.ctypes.data_as(dp),
                    x.ctypes.data_as(dp), 1000, 1e-12, ctypes.byref(w), ctypes.byref(it))
            if rc != 0:
                kkt = math.inf
            worst[start] = max(worst[start], it.value)
            gr = H @ x + g
            pg = np.where((x <= lb) & (gr > 0), 0.0, np.where((x >= ub) & (gr < 0), 0.0, gr))
            kkt = max(kkt, float(np.max(np.abs(pg))) / max(1.0, float(np.max(np.abs(g)))))
    return {"n": n, "samples": n_samples, "worst_iterations_from_clipped": worst["clipped"],
            "worst_iterations_from_zero": worst["zero"], "max_relative_projected_gradient": kkt,
            "kkt_ok": bool(kkt <= 1e-9)}


def _parse_bench(out: str) -> dict:
    res: dict = {"largest_qp_iterations": int(re.search(r"largest seen (\d+)", out).group(1)),
                 "qp_iteration_limit": int(re.search(r"iteration limit (\d+)", out).group(1))}
    for key, label in (("all", "all steps"), ("unconstrained", "unconstrained"), ("QP", "QP")):
        m = re.search(rf"{label}\s+(\d+) steps(?:\s+median (\S+) us\s+p99 (\S+) us\s+max (\S+) us)?", out)
        n = int(m.group(1))
        res[key] = {"n": n, **({"median_us": float(m.group(2)), "p99_us": float(m.group(3)),
                                "max_us": float(m.group(4))} if n else {})}
    return res


def run_case(name, model, controller, overrides, stat, target, repeats, work: Path, stress_samples: int,
             daqp_src: Path | None) -> dict:
    exp = Experiment.from_model(model)
    ctrl = exp.make_controller(controller, solver="daqp", **overrides)
    res = export_mpc_df(ctrl, work)
    cap = _QPCapture(ctrl)
    rec, _ = record(exp, cap)
    replay = write_replay(work / "replay.bin", rec)
    cmp = compare(load_library(res), rec)
    ok = cmp.max_abs_du <= 1e-9 and cmp.max_rel_dv <= 1e-9 and bool(np.all(cmp.status_C == cmp.status_py))
    code, out = run_program(build_program(work, res.tag, "bench"), str(replay), str(repeats))
    if code != 0:
        raise RuntimeError(out)
    b = _parse_bench(out)
    b["by_iterations"] = {int(m.group(1)): {"n": int(m.group(2)), "median_us": float(m.group(3)),
                                            "p99_us": float(m.group(4)), "max_us": float(m.group(5))}
                          for m in re.finditer(r"QP, (\d+) iter\s+(\d+) steps\s+median (\S+) us\s+p99 (\S+) us\s+"
                                               r"max (\S+) us", out)}
    stress = _stress(work / f"lib{res.tag}.so", res.data.Hs, res.data.lbs, res.data.ubs, stress_samples)
    measured = b[stat].get("median_us", math.nan)
    return {
        "case": name, "model": model, "controller": controller,
        "overrides": {k: float(v) for k, v in overrides.items()},
        "steps": rec.n_steps, "repeats": repeats,
        "replay": {"max_abs_du": cmp.max_abs_du, "max_rel_dv": cmp.max_rel_dv, "qp_steps": cmp.n_qp_steps,
                   "c_qp_iterations_max": int(cmp.qp_iterations.max(initial=0)), "check_passed": ok},
        "bench": b, "target": {"statistic": f"median over {stat} steps", "target_us": target,
                               "measured_us": measured, "met": bool(measured <= target)},
        "daqp_one_shot": _daqp(cap.qps),
        "qp_stress": stress,
        "qp_c_comparison": _daqp_c(cap.qps, daqp_src, work, repeats) if daqp_src is not None else {},
    }


def _parse_rows_bench(out: str) -> dict:
    res: dict = {}
    for label in ("all steps", "hold kept", "hold re-discretized", "1 QP solve", "2 QP solves", "3 QP solves"):
        m = re.search(rf"{label}\s+(\d+) steps\s+median (\S+) us\s+p99 (\S+) us\s+max (\S+) us", out)
        if m:
            res[label] = {"n": int(m.group(1)), "median_us": float(m.group(2)), "p99_us": float(m.group(3)),
                          "max_us": float(m.group(4))}
    res["phases_median_us"] = {m.group(1).strip(): float(m.group(2))
                               for m in re.finditer(r"phase (.+?)\s+median (\S+) us", out)}
    return res


def run_rows_case(name, model, scenario, controller, overrides, stat, target, repeats, work: Path) -> dict:
    """One export of the step with rows: replay against the Python step, then the C bench (module docstring)."""
    exp = Experiment.from_model(model, scenario=scenario, command="export")
    ctrl = exp.make_controller(controller, solver="daqp", engine="python", **overrides)
    res = export_mpc_df(ctrl, work, experiment=exp)
    lib = load_library(res)
    cmp = compare_rows(lib, res.recording)
    lib.close()
    tol = float(rows_tolerance(res.data)[0])
    ok = cmp.max_rel_u <= tol and cmp.max_rel_plan <= tol and cmp.n_status_mismatches == 0
    code, out = run_program(build_program(work, res.tag, "bench"), str(res.files["replay"]), str(repeats))
    if code != 0:
        raise RuntimeError(out)
    b = _parse_rows_bench(out)
    measured = b[stat]["median_us"]
    return {"case": name, "model": model, "scenario": scenario, "steps": res.recording.n_steps, "repeats": repeats,
            "replay": {"max_rel_u": cmp.max_rel_u, "max_rel_plan": cmp.max_rel_plan, "tolerance": tol,
                       "qp_solves": int(cmp.solves.sum()), "hold_updates": int(cmp.hold_updates.sum()),
                       "check_passed": bool(ok)},
            "bench": b, "target": {"statistic": f"median over {stat}", "target_us": target, "measured_us": measured,
                                   "met": bool(measured <= target)}}


def _rows_table(rows: list[dict]) -> str:
    lines = ["| case (step with rows) | steps (QP solves, re-condensings) | replay max rel u / plan | median / p99 / "
             "max all [us] | hold kept median | re-condensing steps median | per-phase medians [us] | target | met |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        b, rp = r["bench"], r["replay"]
        ph = ", ".join(f"{k} {v:.2f}" for k, v in b["phases_median_us"].items())
        hk, hr = b.get("hold kept", {}), b.get("hold re-discretized", {})
        lines.append(
            f"| {r['case']} | {r['steps']} ({rp['qp_solves']}, {rp['hold_updates']}) | {rp['max_rel_u']:.2g} / "
            f"{rp['max_rel_plan']:.2g}{'' if rp['check_passed'] else ' FAILED'} | {b['all steps']['median_us']:.2f} / "
            f"{b['all steps']['p99_us']:.2f} / {b['all steps']['max_us']:.1f} | {hk.get('median_us', math.nan):.2f} | "
            f"{hr.get('median_us', math.nan):.2f} | {ph} | {r['target']['statistic']} <= {r['target']['target_us']} us "
            f"| {'yes' if r['target']['met'] else 'NO'} ({r['target']['measured_us']:.2f}) |")
    return "\n".join(lines)


def _table(rows: list[dict]) -> str:
    lines = ["| case | steps (QP) | replay max du / dv_rel | median / p99 / max all [us] | QP steps median / p99 "
             "[us] | C QP iter max | DAQP one-shot iter max, setup+solve median [us]; warm iter max, "
             "solve median [us] | target | met |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        b, q, d = r["bench"], r["bench"]["QP"], r["daqp_one_shot"]
        qp = f"{q['median_us']:.3f} / {q['p99_us']:.3f}" if q["n"] else "-"
        dq = f"{d['iterations_max']}, {d['setup_plus_solve_median_us']:.2f}" if d["n"] else "-"
        if "warm_solve_median_us" in d:
            dq += f"; warm {d['warm_iterations_max']}, {d['warm_solve_median_us']:.2f}"
        lines.append(
            f"| {r['case']} | {r['steps']} ({r['replay']['qp_steps']}) | {r['replay']['max_abs_du']:.2g} / "
            f"{r['replay']['max_rel_dv']:.2g}{'' if r['replay']['check_passed'] else ' FAILED'} | "
            f"{b['all']['median_us']:.3f} / {b['all']['p99_us']:.3f} / {b['all']['max_us']:.1f} | {qp} | "
            f"{b['largest_qp_iterations']} | {dq} | {r['target']['statistic']} <= {r['target']['target_us']} us | "
            f"{'yes' if r['target']['met'] else 'NO'} ({r['target']['measured_us']:.3f}) |")
    lines += ["", "| case | QP steps by iterations: n, median / max [us] | random-QP worst iterations (clipped start, "
              "zero start), n | KKT |", "|---|---|---|---|"]
    for r in rows:
        by = ", ".join(f"{k} it: {v['n']}, {v['median_us']:.3f} / {v['max_us']:.1f}"
                       for k, v in sorted(r["bench"]["by_iterations"].items())) or "-"
        st = r["qp_stress"]
        lines.append(f"| {r['case']} | {by} | {st['worst_iterations_from_clipped']}, {st['worst_iterations_from_zero']}"
                     f" (n = {st['n']}, {st['samples']} QPs) | {'ok' if st['kkt_ok'] else 'FAILED'} |")
    cmp_rows = [r for r in rows if r.get("qp_c_comparison") and "daqp_one_shot" in r["qp_c_comparison"]]
    if cmp_rows:
        lines += ["", "QP solvers in C on the recorded QPs (median / p99 [us], max iterations):", "",
                  "| case | DAQP one-shot | DAQP warm (setup once) | boxqp from 0 | boxqp from clipped unconstrained "
                  "(the export's start) | differing from DAQP by > 1e-9 |", "|---|---|---|---|---|---|"]
        for r in cmp_rows:
            q = r["qp_c_comparison"]

            def cell(k: str, q: dict = q) -> str:
                return f"{q[k]['median_us']:.3f} / {q[k]['p99_us']:.3f}, {q[k]['max_iterations']}" if k in q else "-"
            lines.append(f"| {r['case']} | {cell('daqp_one_shot')} | {cell('daqp_warm')} | {cell('boxqp_from_zero')} | "
                         f"{cell('boxqp_from_clipped_unconstrained')} | {q['differing_from_daqp']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=50, help="passes over each recording (default 50)")
    ap.add_argument("--stress", type=int, default=20000, help="random QPs per case for the worst-case iterations")
    ap.add_argument("--daqp-src", default=None, metavar="CSRC",
                    help="DAQP's C sources (the csrc folder of `pip download --no-deps --no-binary :all: daqp`): "
                    "also time DAQP in C on the same QPs")
    ap.add_argument("--out", default=None, help="directory for bench_export.json / .txt (default: print only)")
    ap.add_argument("--rows-only", action="store_true", help="only the cases with QP rows (ROWS_CASES)")
    args = ap.parse_args(argv)
    info = machine_info()
    rows, rows_qp = [], []
    with tempfile.TemporaryDirectory(prefix="bench_export_") as tmp:
        for i, case in enumerate(() if args.rows_only else CASES):
            rows.append(run_case(*case, args.repeats, Path(tmp) / f"case{i}", args.stress,
                                 Path(args.daqp_src) if args.daqp_src else None))
        for i, case in enumerate(ROWS_CASES):
            rows_qp.append(run_rows_case(*case, args.repeats, Path(tmp) / f"rows{i}"))
    text = (f"flatmpc export: C step time, {info.cpu_model}, {info.usable_cpus} usable CPUs, load average "
            f"{info.load_average[0]:.2f} (shared machine: compare ratios within one run)\n\n"
            + (_table(rows) + "\n\n" if rows else "") + _rows_table(rows_qp) + "\n")
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_export.json").write_text(json.dumps({"machine": info.as_dict(), "cases": rows,
                                                            "rows_cases": rows_qp}, indent=2))
        (out / "bench_export.txt").write_text(text)
    return 0 if all(r["replay"]["check_passed"] and r["qp_stress"]["kkt_ok"] for r in rows) and all(
        r["replay"]["check_passed"] for r in rows_qp) else 1


if __name__ == "__main__":
    sys.exit(main())
