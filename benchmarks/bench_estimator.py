"""The estimators' own step time, apart from any controller's.

    python benchmarks/bench_estimator.py [--steps 3000] [--repeat 5]

For the quarter car with its declared sensors (3 measurements, 7 augmented states: x and zr, zr',
zr''), per estimator (EKF, UKF), evaluation path (compiled C, CasADi's buffer VM) and preview
(none, DF-FF; 20 rows, MPC-DF on highway_bump): the time of ``est.step`` (one FastFunction call:
predict, update, dbar and preview) on recorded closed-loop measurements, ``perf_counter_ns`` around
each call, the first 100 steps of each repeat dropped; and the same estimator inside the closed
loop (``result.estimate.step_time`` of DF-FF on highway_bump, the controller's step in between).
Writes ``benchmarks/results/bench_estimator.{json,txt}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)

    import flatmpc
    from flatmpc.estimation import make_estimator

    qc = flatmpc.load_model("quarter_car")
    exp = flatmpc.Experiment.from_model(qc, scenario="highway_bump", estimator="ekf")
    rec = exp.run("dfff")  # measurements and inputs of a real closed loop to replay
    ys, us = rec.estimate.y, rec.u
    rows = []
    for kind in ("ekf", "ukf"):
        for mode in ("compiled", "buffer"):
            for n_preview in (0, 20):
                est = make_estimator(kind, qc.system, Ts=0.005, n_dbar_orders=3, n_preview=n_preview,
                                     fast_mode=mode)
                times = []
                for _ in range(args.repeat):
                    est.reset(rec.x[0])
                    t = np.empty(args.steps, dtype=np.int64)
                    clock = time.perf_counter_ns
                    n = len(ys)
                    for k in range(args.steps):
                        j = k % n
                        w = us[j - 1] if j else np.zeros(1)
                        t0 = clock()
                        est.step(ys[j], w, j > 0, True)
                        t[k] = clock() - t0
                    times.append(t[100:])
                st = np.concatenate(times) * 1e-3
                rows.append({"estimator": kind, "mode": est.mode, "preview_rows": n_preview,
                             "instructions": int(est._ff.function.n_instructions()),
                             "median_us": float(np.median(st)), "p99_us": float(np.percentile(st, 99)),
                             "max_us": float(np.max(st))})
    loop = {}
    for kind in ("ekf", "ukf"):
        e = flatmpc.Experiment.from_model(qc, scenario="highway_bump", estimator=kind)
        for name in ("dfff", "mpc-df"):
            r = e.run(name)
            st = r.estimate.step_time[10:] * 1e6
            loop[f"{kind} with {name}"] = {"median_us": float(np.median(st)), "p99_us": float(np.percentile(st, 99)),
                                           "controller_median_us": float(np.median(r.step_time) * 1e6),
                                           "mode": r.metadata.get("estimator_eval")}
    machine = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
               "load_average": list(os.getloadavg()), "python": platform.python_version()}
    lines = [f"estimator step time, quarter car (7 states, 3 sensors), {args.steps} steps x {args.repeat}; "
             f"load average {machine['load_average'][0]:.2f} on {machine['cores']} cores",
             f"{'estimator':<10}{'mode':<10}{'preview':>8}{'SX instr':>10}{'median us':>11}{'p99 us':>9}{'max us':>9}"]
    for r in rows:
        lines.append(f"{r['estimator']:<10}{r['mode']:<10}{r['preview_rows']:>8}{r['instructions']:>10}"
                     f"{r['median_us']:>11.2f}{r['p99_us']:>9.2f}{r['max_us']:>9.1f}")
    lines.append("in the closed loop (highway_bump, 200 steps; the controller's step in between):")
    for k, v in loop.items():
        lines.append(f"  {k:<16} estimator median {v['median_us']:.1f} us, p99 {v['p99_us']:.1f} us ({v['mode']}); "
                     f"controller median {v['controller_median_us']:.1f} us")
    text = "\n".join(lines)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_estimator.txt").write_text(text + "\n")
    (args.out / "bench_estimator.json").write_text(json.dumps({"machine": machine, "rows": rows, "closed_loop": loop},
                                                              indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
