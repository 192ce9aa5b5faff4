"""Every QP backend on box-active QPs recorded from real closed-loop steps; picks the default.

For each horizon Np (default 5, 20, 40, 100, 200) it finds v limits under which MPC-DF's box is
active on at least half of the quarter car's closed-loop steps
(:func:`flatmpc.bench.binding_bounds`), records the QPs MPC-DF hands to its backend at every step
of that closed loop (:func:`flatmpc.bench.record_qp_sequence`), and solves the recorded sequence
with DAQP direct, ProxSuite direct, boxqp direct (flatmpc's own box-QP C solver, the exported
controller's; :mod:`flatmpc.qp.boxqp_direct`) and every installed qpsolvers backend,
**interleaved** (solve k with every backend, rotating the order, before solve k + 1) so that load
from other processes spreads over all of them. Every solution is KKT-checked (:func:`flatmpc.qp.kkt_residuals`,
relative residuals <= 1e-6). It reports the backend with the lowest median over the cases among
those that pass on every case (solved and KKT) and at every Np, and per case the fastest passing
backend beside the one MPC-DF's ``solver="auto"`` takes there
(:data:`flatmpc.controllers.mpc_df.c_engine.BOXQP_MAX_NU`): the per-case line is the measurement
behind that rule.

    python benchmarks/bench_qp_box.py [--horizons 5,20,100,200] [--steps N] [--out DIR]

Writes ``bench_qp_box.json`` and ``bench_qp_box.txt`` into ``--out`` (default
``benchmarks/results``). The machine and its load are recorded.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from flatmpc.bench import binding_bounds, machine_info, record_qp_sequence, replay_qp_sequence
from flatmpc.controllers.mpc_df.c_engine import BOXQP_MAX_NU
from flatmpc.experiment import Experiment
from flatmpc.qp import QPSettings, installed_qpsolvers
from flatmpc.qp.factory import DEFAULT_SOLVER

RESULTS = Path(__file__).resolve().parent / "results"
KKT_TOL = 1e-6


@contextlib.contextmanager
def _quiet():
    """Send C-level stdout to /dev/null (OSQP prints from C every solve)."""
    sys.stdout.flush()
    saved, null = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def main(argv: list[str] | None = None) -> int:
    """Run the study and write the two files; returns 0 when some backend passes every case."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--horizons", default="5,20,40,100,200")
    ap.add_argument("--steps", type=int, default=None, help="closed-loop steps (default: the whole scenario)")
    ap.add_argument("--share", type=float, default=0.5, help="required share of box-active steps (default 0.5)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    a = ap.parse_args(argv)
    horizons = [int(h) for h in a.horizons.split(",") if h.strip()]
    solvers = ["daqp", "proxsuite", "boxqp", *(f"qpsolvers:{b}" for b in installed_qpsolvers())]
    settings = QPSettings()
    m0 = machine_info()
    print(f"machine: {m0.summary()}")
    t_all = time.perf_counter()
    exp = Experiment.from_model("quarter_car", input_hold="zoh", keep_going_on_divergence=True,
                                duration=None if a.steps is None else a.steps * 0.005)
    cases = []
    for Np in horizons:
        base = {"Np": Np, "fast_mode": "buffer"}
        t0 = time.perf_counter()
        with _quiet():
            b = binding_bounds(exp, base, a.share)
            seq = record_qp_sequence(exp, {**base, "v_min": b["v_min"], "v_max": b["v_max"]})
        t1 = time.perf_counter()
        with _quiet():
            res = replay_qp_sequence(seq, solvers, settings, kkt_tol=KKT_TOL)
        print(f"Np = {Np}: {len(seq)} QPs of {seq.n} variables, box active on {100 * seq.box_share:.0f} % "
              f"(v limits {b['v_max']}), recorded in {t1 - t0:.1f} s, replayed in {time.perf_counter() - t1:.1f} s")
        cases.append({"Np": Np, "n": seq.n, "solves": len(seq), "box_active_share": seq.box_share,
                      "v_max": list(b["v_max"]), "recorded_fallbacks": seq.fallbacks,
                      "hessian_condition": float(np.linalg.cond(seq.problem.H)),
                      "backends": {s: r.as_dict() for s, r in res.items()}})
    passing = [s for s in solvers if all(c["backends"].get(s, {}).get("passed") for c in cases)]
    score = {s: float(np.median([c["backends"][s]["median_s"] for c in cases])) for s in passing}
    default = min(score, key=score.__getitem__) if score else None
    # per case: the fastest backend that passes it, against what MPC-DF's solver="auto" takes there
    for c in cases:
        ok = {s: d["median_s"] for s, d in c["backends"].items() if d.get("passed") and d["median_s"] is not None}
        c["fastest_passing"] = min(ok, key=ok.__getitem__) if ok else None
        c["auto_solver"] = "boxqp" if c["n"] <= BOXQP_MAX_NU else DEFAULT_SOLVER
    m1 = machine_info()
    doc = {"schema": "flatmpc-bench-qp-box/1", "model": "quarter_car", "hold": "zoh", "kkt_tol": KKT_TOL,
           "settings": {"eps_abs": settings.eps_abs, "eps_rel": settings.eps_rel, "max_iter": settings.max_iter,
                        "warm_start": settings.warm_start},
           "machine_start": m0.as_dict(), "machine_end": m1.as_dict(), "cases": cases,
           "passing_every_case": passing, "fastest_passing": default, "wall_s": time.perf_counter() - t_all}
    lines = [f"box-active QPs from the quarter car's closed loop (hold zoh), KKT tol {KKT_TOL:g}",
             f"machine at start: {m0.summary()}", f"machine at end:   {m1.summary()}", ""]
    head = f"{'backend':22s}" + "".join(f"{'Np=' + str(c['Np']) + ' med/p99 us':>24s}" for c in cases) + "  passes"
    lines.append(head)
    for s in solvers:
        row = f"{s:22s}"
        for c in cases:
            d = c["backends"].get(s)
            if d is None or d["median_s"] is None:
                row += f"{'error':>24s}"
                continue
            flag = "" if d["passed"] else f" ({d['not_solved']}u/{d['kkt_failures']}k)"
            row += f"{1e6 * d['median_s']:>11.1f}/{1e6 * d['p99_s']:<8.0f}{flag:>5s}"
        lines.append(row + ("  every case" if s in passing else "  NO"))
    per = [f"Np={c['Np']}: {c['n']} variables, box active {100 * c['box_active_share']:.0f} %, "
           f"cond(H) {c['hessian_condition']:.3g}, ProxSuite cold retries {c['backends']['proxsuite']['cold_retries']}"
           for c in cases]
    lines += ["", "per case: " + "; ".join(per), "(Nu/Mk: N solves not SOLVED, M failing the KKT check)",
              f"fastest backend passing every case (lowest median of the per-case medians): {default}",
              "fastest passing backend per case, and MPC-DF's solver='auto' there (boxqp up to "
              f"{BOXQP_MAX_NU} variables, else {DEFAULT_SOLVER}): "
              + "; ".join(f"Np={c['Np']}: {c['fastest_passing']} / auto {c['auto_solver']}" for c in cases)]
    text = "\n".join(lines)
    print(text)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "bench_qp_box.txt").write_text(text + "\n")
    (a.out / "bench_qp_box.json").write_text(json.dumps(doc, indent=2, allow_nan=False, default=float) + "\n")
    print(f"wrote {a.out / 'bench_qp_box.json'}, {a.out / 'bench_qp_box.txt'}")
    return 0 if default is not None else 1


if __name__ == "__main__":
    sys.exit(main())
