"""Every controller's step time on the paper scenario, recorded into ``benchmarks/results/``.

Runs :func:`flatmpc.bench.run_bench` on the suite (MPC-DF by default, compiled and buffer mode;
every QP backend solving at every step; every backend with the box active on >= 50 % of the
steps; the inner-loop hold with the plant's input-map evaluations timed in; NMPC-IPOPT,
NMPC-SQP, DF-FF, passive) over the full paper scenario (quarter car, paper road, 2800 steps of
5 ms), each configuration checked against its reference, and writes ``<stem>.json`` (schema in
``benchmarks/README.md``), ``<stem>.txt`` (the table) and ``<stem>.png`` (step-time distributions).

    python benchmarks/bench_controllers.py [--repeat 5] [--steps N] [--controllers suite] [--out DIR]
    python benchmarks/bench_controllers.py --model flexible_joint --stem bench_controllers_flexible_joint \
        --warmup 20 --controllers mpc-df,mpc-df@Np=5,mpc-df@box=binding,...

The project's performance targets (:data:`flatmpc.bench.DEFAULT_TARGETS`, each measured on rows of
the scenario it is stated for) are evaluated here and printed with the table; ``flatmpc bench``
reports the run's own figures only.

Exit code 1 when a configuration fails its correctness check (everything is still written).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from flatmpc.bench import DEFAULT_TARGETS, BenchOptions, run_bench

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    """Run the suite and write the three files; returns the exit code."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--controllers", default="suite", help="comma-separated configurations (default: suite)")
    ap.add_argument("--model", default="quarter_car")
    ap.add_argument("--road", default=None)
    ap.add_argument("--steps", type=int, default=None, help="steps per run (default: the whole scenario)")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per configuration (default 5)")
    ap.add_argument("--warmup", type=int, default=100, help="steps dropped per run (default 100)")
    ap.add_argument("--hold", default=None, choices=("zoh", "inner_loop"),
                    help="input hold of rows without @hold= (default: flatmpc compare's)")
    ap.add_argument("--reference", default=None, help="an earlier bench_controllers.json to reproduce")
    ap.add_argument("--out", type=Path, default=RESULTS, help=f"output folder (default {RESULTS})")
    ap.add_argument("--stem", default="bench_controllers", help="file name stem (default bench_controllers)")
    a = ap.parse_args(argv)
    opts = BenchOptions(model=a.model, road=a.road, steps=a.steps, repeat=a.repeat, warmup=a.warmup,
                        input_hold=a.hold)
    report = run_bench(a.controllers, opts, reference=a.reference, progress=print, targets=DEFAULT_TARGETS)
    text = report.table()
    print(text)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / f"{a.stem}.txt").write_text(text + "\n")
    for p in (report.write_json(a.out / f"{a.stem}.json"), report.plot(a.out / f"{a.stem}.png")):
        print(f"wrote {p}")
    return 0 if report.passed else 1


if __name__ == "__main__":
    sys.exit(main())
