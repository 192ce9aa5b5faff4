"""``flatmpc bench``: every controller's step timed over the closed-loop scenario, each checked.

Examples::

    flatmpc bench                                         # the quick set on the model's bench scenario (~1 min)
    flatmpc bench --controllers suite                     # every backend, box=binding and inner-loop rows
    flatmpc bench --scenario default --controllers mpc-df,mpc-df@box=binding   # the quarter car's paper scenario
    flatmpc bench --controllers mpc-df,mpc-df@solver=daqp,nmpc-ipopt --steps 1000 --repeat 5
    flatmpc bench --json out.json --reference benchmarks/results/bench_controllers.json
    flatmpc bench --scaling --json scaling.json --png scaling.png
    flatmpc bench --controllers mpc-df@box=binding,mpc-df@box=binding@solver=daqp,mpc-df@hold=inner_loop

Without ``--scaling`` it runs :func:`flatmpc.bench.run_bench` and prints the timing table
(median/p90/p99/max/mean, share over the deadline, speed-up against NMPC-IPOPT in the same run),
MPC-DF's breakdown, NMPC's solver time and the machine; its header names the scenario
(``--scenario``, else the model's bench scenario; a row's ``@scenario=`` wins). The default rows
are the ``quick`` set (:func:`flatmpc.bench.specs.quick_specs`); ``--controllers suite`` runs the
project's full suite. A row of either set that cannot apply to the model or scenario (it cannot
be built there, its closed loop diverges, a box that cannot bind, a box-only solver on a scenario
with QP rows) is skipped with the reason; a row named in ``--controllers`` keeps its error. A row whose run takes
longer than ``--row-budget`` seconds is stopped and skipped with its step time. Progress lines
name each finished row and the time left; Ctrl-C keeps the finished rows (printed, and written
with ``--json``; exit 130). The project's own performance targets are checked by
``benchmarks/bench_controllers.py``, not here. Every row states
its input hold (``--hold``, default the same as ``flatmpc compare``; a row's ``@hold=`` wins);
under ``inner_loop`` the plant's input-map evaluations are timed into the step. ``--scaling`` runs
:func:`flatmpc.bench.run_scaling` (step time against Np, a table and, with ``--png``, a log-log
plot). ``--json FILE`` writes every figure (schema in ``benchmarks/README.md``); ``--png FILE``
the step-time distributions (or the scaling plot).

Exit codes: 0 every configuration passed its correctness check, 1 one failed (everything is
still printed and written), 130 interrupted (the finished rows printed and written), 2 a usage
error before any timed run (unknown controller, option, model, scenario or road, the message
lists the valid names; a malformed case; flags that do not go together; a case's ``@KEY=VALUE``
that its controller refuses while it builds without it).
"""

from __future__ import annotations

import argparse
import sys

from flatmpc.cli._args import UsageError, int_list, nonnegative_int, positive_float, positive_int

__all__ = ["HELP", "configure", "run"]

DEFAULT_ROW_BUDGET = 30.0
"""Seconds one closed-loop run of a bench row may take before the row is skipped (``--row-budget``)."""

HELP = "time every controller's step over the closed-loop scenario (with a correctness check); --scaling for Np"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench`` arguments to ``parser``."""
    parser.add_argument(
        "--controllers", default=None,
        help="comma-separated configurations NAME[@KEY=VALUE...], e.g. mpc-df,mpc-df@solver=daqp,nmpc-ipopt; "
        "'quick' is the default set (about a minute), 'suite' every backend, box=binding and inner-loop row "
        "(default: quick; with --scaling: mpc-df with and without the QP at every step, nmpc-ipopt, nmpc-sqp)",
    )
    parser.add_argument("--row-budget", type=positive_float, default=DEFAULT_ROW_BUDGET, metavar="SECONDS",
                        help="wall time one run of a row may take; a slower row is stopped and skipped with its "
                        f"step time (default {DEFAULT_ROW_BUDGET:g})")
    parser.add_argument("--model", default="quarter_car", help="bundled model name or model .py (default quarter_car)")
    parser.add_argument("--scenario", default=None, metavar="NAME",
                        help="a named scenario of the model file (its scenarios(); 'default' is scenario()) for the "
                        "rows without @scenario= (default: the model's bench scenario, the quarter car's "
                        "highway_bump; with --scaling: scenario())")
    parser.add_argument("--road", default=None,
                        help="road name (default: the scenario's road; with --scaling: bump)")
    parser.add_argument("--steps", type=positive_int, default=None,
                        help="closed-loop steps per run (default: the scenario's duration / Ts; with --scaling 400)")
    parser.add_argument("--repeat", type=positive_int, default=None,
                        help="timed runs per configuration, after the instrumented run 0 (default 3; scaling 1)")
    parser.add_argument("--warmup", type=nonnegative_int, default=None,
                        help="steps dropped at the start of every timed run (default 0: whole runs; scaling 20)")
    parser.add_argument("--hold", choices=("zoh", "inner_loop"), default=None,
                        help="the plant's input hold of rows without @hold= (default: flatmpc compare's, zoh)")
    parser.add_argument("--deadline", type=positive_float, default=None,
                        help="real-time deadline per step [s] for the over-deadline share (default: Ts)")
    parser.add_argument("--json", default=None, metavar="FILE", help="write every figure as JSON to FILE")
    parser.add_argument("--reference", default=None, metavar="FILE",
                        help="a JSON from an earlier `flatmpc bench --json` on the same scenario: every "
                        "configuration it holds must reproduce its recorded closed-loop figures")
    parser.add_argument("--scaling", action="store_true", help="run the scaling study over the horizon Np instead")
    parser.add_argument("--horizons", type=int_list, default=None,
                        help="with --scaling: comma-separated Np values (default 5,10,20,40,80)")
    parser.add_argument("--nmpc-steps", type=positive_int, default=None,
                        help="with --scaling: NMPC steps per run from Np = 40 on (default 200)")
    parser.add_argument("--png", default=None, metavar="FILE",
                        help="save a plot to FILE: the step-time distributions, or with --scaling the log-log plot")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark described by ``args``; returns the exit code."""
    from flatmpc.errors import ConfigurationError
    from flatmpc.simulation.files import check_output_file

    for flag in ("json", "png"):  # output targets checked before any work
        if getattr(args, flag) is not None:
            check_output_file(getattr(args, flag), f"--{flag} file")
    if args.scaling:
        return _run_scaling(args)
    for name in ("horizons", "nmpc_steps"):
        if getattr(args, name) is not None:
            raise UsageError(f"--{name.replace('_', '-')} applies to --scaling only; add --scaling or drop it.")
    from flatmpc.bench import BenchOptions, run_bench
    from flatmpc.bench.specs import expand_specs

    try:  # a malformed case is the command line's (an unknown name raises UnknownOptionError: exit 2 too)
        expand_specs(args.controllers or "quick")
    except ConfigurationError as exc:
        raise UsageError(f"--controllers: {' '.join(str(exc).split())}") from None
    kw = {k: getattr(args, k) for k in ("repeat", "warmup") if getattr(args, k) is not None}
    opts = BenchOptions(model=args.model, road=args.road, steps=args.steps, deadline=args.deadline,
                        input_hold=args.hold, scenario=args.scenario, row_budget=args.row_budget, **kw)
    # run_bench parses every configuration before any work: an unknown name costs nothing
    try:
        report = run_bench(args.controllers or "quick", opts, reference=args.reference, progress=_say)
    except ConfigurationError as exc:  # built before any timed run: a case's @KEY=VALUE it refuses is a usage error
        if not getattr(exc, "usage_error", False) and (found := _refused_case_option(args)) is not None:
            raise found from None
        raise
    print(report.table())
    from flatmpc.cli._warnings import warning_lines

    for line in warning_lines(report.warnings):  # as flatmpc compare says them
        print(line, file=sys.stderr)
    if args.json is not None:
        print(f"wrote {report.write_json(args.json)}")
    if args.png is not None and report.rows:
        print(f"wrote {report.plot(args.png)}")
    if report.interrupted:
        return 130
    return 0 if report.passed else 1


def _refused_case_option(args: argparse.Namespace) -> Exception | None:
    """The OptionValueError of the first ``--controllers`` case whose own ``@KEY=VALUE`` options its controller
    refuses (it builds without them; :func:`flatmpc.compare.build.build_controller`), or None."""
    from flatmpc.bench.specs import SETS, CaseSpec
    from flatmpc.compare.build import OptionValueError, build_controller
    from flatmpc.errors import reraise_interrupt
    from flatmpc.experiment import Experiment

    typed = [p.strip() for p in (args.controllers or "").split(",") if p.strip() and p.strip() not in SETS]
    for text in typed:
        spec = CaseSpec.parse(text)
        if not spec.kwargs:
            continue
        try:
            exp = Experiment.from_model(args.model, scenario=spec.row.get("scenario", args.scenario))
            build_controller(exp, spec.controller, spec.kwargs, given=spec.kwargs)
        except OptionValueError as exc:
            return exc
        except Exception as exc:  # another refusal: the bench's own error stands
            reraise_interrupt(exc)
    return None


def _say(line: str) -> None:
    print(line, flush=True)


def _run_scaling(args: argparse.Namespace) -> int:
    from flatmpc.bench import ScalingOptions, run_scaling

    if args.reference is not None or args.deadline is not None or args.hold is not None:
        raise UsageError("--reference, --deadline and --hold apply to the controller bench, not to --scaling.")
    if args.row_budget != DEFAULT_ROW_BUDGET:
        raise UsageError("--row-budget applies to the controller bench, not to --scaling; drop it.")
    kw: dict = {"model": args.model}
    if args.controllers is not None:
        kw["controllers"] = tuple(p.strip() for p in args.controllers.split(",") if p.strip())
    for name, key in (("scenario", "scenario"), ("road", "road"), ("steps", "steps"), ("repeat", "repeat"),
                      ("warmup", "warmup"), ("horizons", "horizons")):
        if getattr(args, name) is not None:
            kw[key] = getattr(args, name)
    if args.nmpc_steps is not None:
        kw["nmpc_steps"] = {40: args.nmpc_steps}
    report = run_scaling(ScalingOptions(**kw), progress=print)
    print(report.table())
    if args.json is not None:
        print(f"wrote {report.write_json(args.json)}")
    if args.png is not None:
        print(f"wrote {report.plot(args.png)}")
    return 0 if report.passed else 1
