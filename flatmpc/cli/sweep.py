"""``flatmpc sweep SPEC.toml --out DIR``: many closed-loop runs on Dask into one results table.

Exit codes (as every command, :mod:`flatmpc.cli`): 0 done (diverged or failed runs are rows with
their outcome), 1 an ``--out`` folder that cannot be written (a file, no permission), 2 a bad
spec (an unknown key, model, controller or option, a bad value), a spec too large, a results
folder of another spec, or an unreachable scheduler (one line on stderr, nothing written).
"""

from __future__ import annotations

import argparse
import sys

from flatmpc.cli._args import positive_int

HELP = "run a sweep (grid, random, Latin hypercube, Monte Carlo) on Dask; results as Parquet and CSV"


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``flatmpc sweep``."""
    parser.add_argument("spec", metavar="SPEC.toml", help="the sweep specification (see flatmpc.sweep.spec)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="results folder; re-running the same spec into it runs only the missing rows")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=positive_int, default=2,
                       help="worker processes of the LocalCluster started for the sweep (default 2)")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="use a running Dask scheduler instead")
    where.add_argument("--serial", action="store_true", help="run in this process, without Dask")
    parser.add_argument("--restart", action="store_true",
                        help="start over: remove the results in DIR of a spec whose experiment differs (without it, "
                             "such a folder is refused and the message names what changed)")
    parser.add_argument("--plot", action="store_true", help="also write pareto.png and distributions.png")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Validate, run, write; bad input exits 2 before anything is written."""
    from flatmpc.errors import FlatMPCError
    from flatmpc.simulation.files import check_output_dir
    from flatmpc.sweep import SpecError, load_spec, run_sweep, validate

    check_output_dir(args.out, "--out folder")  # before any work: no cluster for an unusable folder (exit 1)
    try:
        spec = load_spec(args.spec)
        validate(spec)
    except FlatMPCError as e:
        print(f"flatmpc sweep: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    try:
        table = run_sweep(spec, args.out, workers=args.workers, scheduler=args.scheduler, serial=args.serial,
                          progress=not args.no_progress, restart=args.restart)
    except SpecError as e:  # raised before anything is written (e.g. an unreachable scheduler)
        print(f"flatmpc sweep: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    counts = table["outcome"].value_counts().to_dict() if len(table) else {}
    print(f"{len(table)} runs in {args.out}/results.parquet and results.csv: "
          + ", ".join(f"{v} {k}" for k, v in counts.items()))
    if args.plot and len(table):
        from flatmpc.model_loader import load_model
        from flatmpc.sweep.plots import column_units, write_plots

        for p in write_plots(table, args.out, units=column_units(load_model(spec.model).system)):
            print(f"wrote {p}")
    return 0
