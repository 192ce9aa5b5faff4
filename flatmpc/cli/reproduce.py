"""``flatmpc reproduce``: the paper's experiment, Tables 2-3, claims, Figures 3-8 and report.

Example::

    flatmpc reproduce --out reproduction/

runs the paper's scenario (quarter car, paper road, Ts = 5 ms, Np = 5, |v| <= 3000, 14 s) for
MPC-DF, DF-FF, the passive suspension, MPC-DF with preview and the diagnostic variants
(:data:`flatmpc.reproduce.runs.DEFAULT_RUNS`), prints one progress line per simulation, then
Tables 2-3 beside the paper's values and the verdict on each headline claim, and writes the
report, figures, ``results.json`` and the run logs into ``--out`` (:func:`flatmpc.reproduce.reproduce`).

Exit codes: 0 when both main simulations (MPC-DF and DF-FF) completed, even if a reference or
diagnostic run failed (that is a finding of the report); 1 when a main simulation failed (the
logs and ``results.json`` are still written, the message names the run and the error); 2 a
usage error.
"""

from __future__ import annotations

import argparse
import sys

from flatmpc.cli._args import positive_float

__all__ = ["HELP", "configure", "run"]

HELP = "run the paper's experiment: Tables 2-3 vs the published values, claims, Figures 3-8, report.md"

_DEFAULT_OUT = "reproduction"




def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``reproduce`` arguments to ``parser``."""
    parser.add_argument("--out", default=_DEFAULT_OUT, metavar="DIR",
                        help="output folder for report.md, results.json, figures and run logs "
                        f"(default {_DEFAULT_OUT})")
    parser.add_argument("--duration", type=positive_float, default=None, metavar="S",
                        help="simulated time [s] of every run (default: the paper's 14 s; shorter only for tests)")


def run(args: argparse.Namespace) -> int:
    """Run the reproduction described by ``args``; returns the exit code."""
    from flatmpc.reproduce import reproduce

    print("flatmpc reproduce: Rodriguez-Guevara et al. 2023, Section 5" +
          ("" if args.duration is None else f" (reduced duration {args.duration:g} s)"), flush=True)
    res = reproduce(args.out, duration=args.duration, progress=lambda line: print(line, flush=True))
    if not res.ok:
        for r in res.failed_main:
            print(f"flatmpc reproduce: error: main simulation {r.spec.label} ({r.spec.id!r}) failed: {r.error}",
                  file=sys.stderr)
        print(f"flatmpc reproduce: no tables, figures or report; the run logs and results.json are in {res.out_dir}",
              file=sys.stderr)
        return 1
    print()
    print(res.text())
    others = [r for r in res.records if not r.spec.main and not r.ok]
    if others:
        print()
        print("Findings: runs that do not complete, as expected (report.md explains them; the exit code stays 0):")
        for r in others:
            print(f"  {r.spec.label} ({r.spec.id}): {_first_sentence(r.error or '')}")
    print()
    print(f"report: {res.out_dir / 'report.md'}  ({res.wall_s:.1f} s in total)")
    return 0


def _first_sentence(text: str) -> str:
    """The error's first sentence (what happened), without the advice that follows it."""
    head = " ".join(text.split()).split(". ", 1)[0]
    return head.rstrip(".") + "."
