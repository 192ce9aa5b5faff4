"""``flatmpc compare``: several controllers on one scenario, one table, JSON/CSV and overlay plots.

Example::

    flatmpc compare --controllers mpc-df,nmpc-ipopt,nmpc-sqp,dfff,passive --road paper --out results/

builds every controller from the model's ``scenario()`` (same Ts, Np, Q, R, v bounds), simulates
each on the same road (:func:`flatmpc.compare.compare`; a ``--road`` other than the scenario's
without ``--duration`` runs the road's natural length, its events plus 2.5 s, and the header
says so), prints a progress line before and after each controller (what runs, then its times and J),
then one table (peak/RMS of the model's quantities, ISO 2631 comfort, actuator force, closed-loop
cost J with the scenario's Q and R, per-step controller time median/p99/max and the share of steps
over the budget) and, with a reference (``--setpoint y=0.01``, steps ``y=0.01@0,0.015@0.5``, ``--transition``; or the
scenario's), J of the error to it and the tracking table (peak/RMS/settling per flat output); with
``--out DIR``, writes ``compare_<model>_<road>.json``, ``.csv`` and ``_trajectories.png``.
A controller that refuses the configuration when it is built (e.g. MPC-DF and a soft limit on a
quantity nonlinear in the state, which only NMPC can express) is not run: its progress line says
why (the controller's message) and what to do, the table, CSV and JSON show it as "refused", and
the other controllers run and are written as usual.

Exit codes: 0 every controller ran without diverging or falling back on more than 10 % of its
steps; 1 some controller did not (it diverged, fell back or applied a safe or last input instead of its own
on more than 10 % of its steps, left the operating region as simulate's rule says (a state beyond its range by
more than the range's width), or refused the configuration: everything
else is still run and written, and the last line on stderr names them); 2 a usage error before any
run (an unknown model, controller, road or option, a bad value, an option value a controller
refuses: the message says which).
"""

from __future__ import annotations

import argparse

from flatmpc.cli._args import (
    add_estimator_arguments,
    add_plant_arguments,
    add_scenario_arguments,
    add_setpoint_arguments,
    add_x0_argument,
    controller_assignment,
    engine_note,
    positive_float,
    positive_int,
    setpoint_reference,
)
from flatmpc.cli._estimation import (
    check_sensor_choice,
    check_sensor_rate,
    estimation_warnings,
    estimator_bandwidth_warning,
)
from flatmpc.cli._limits import soft_limit_note

__all__ = ["HELP", "configure", "run"]

HELP = ("run several controllers on one scenario and compare metrics, closed-loop cost and step time; exit 1 when "
        "some controller diverged, fell back on > 10 % of its steps or refused the configuration (the others still "
        "run and are written), 2 on a usage error")

_DEFAULT = "mpc-df,nmpc-ipopt,nmpc-sqp,dfff,passive"




def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``compare`` arguments to ``parser``."""
    parser.add_argument("--controllers", default=_DEFAULT,
                        help=f"comma-separated controller names (default {_DEFAULT})")
    parser.add_argument("--road", default=None, help="road name (default: the scenario's road), e.g. paper, iso8608:C")
    parser.add_argument("--model", default="quarter_car", help="bundled model name or model .py (default quarter_car)")
    parser.add_argument("--duration", type=positive_float, default=None, help="simulated time [s] (default: scenario)")
    parser.add_argument("--budget", type=positive_float, default=None,
                        help="real-time budget per step [s] for the over-budget share (default: Ts)")
    add_scenario_arguments(parser)
    add_x0_argument(parser)
    add_plant_arguments(parser)
    add_setpoint_arguments(parser)
    add_estimator_arguments(parser)
    parser.add_argument("--out", default=None, metavar="DIR", help="write JSON, CSV and the PNG overlay into DIR")
    parser.add_argument("--no-plots", action="store_true", help="with --out: skip the PNG")
    parser.add_argument("--set", dest="overrides", type=controller_assignment, action="append", default=[],
                        metavar="CONTROLLER.KEY=VALUE",
                        help="override an option of one compared controller (repeatable), e.g. "
                        "--set mpc-df.prediction_hold=v --set nmpc-ipopt.Np=30")
    parser.add_argument("--integrator", choices=("rk4", "cvodes"), default="rk4", help="plant integrator (default rk4)")
    parser.add_argument("--substeps", type=positive_int, default=4,
                        help="RK4 substeps per Ts of the plant and of NMPC's prediction (default 4)")
    parser.add_argument(
        "--input-hold", choices=("zoh", "inner_loop"), default="zoh",
        help="zoh (default): u held over Ts for every controller, where NMPC is exact; inner_loop: flat "
        "controllers hold v and evaluate their input map continuously",
    )


def _overrides(sets: list[tuple[str, str, object]]) -> dict[str, dict[str, object]]:
    """``--set CONTROLLER.KEY=VALUE`` entries as compare()'s overrides: controller name -> options."""
    out: dict[str, dict[str, object]] = {}
    for name, key, value in sets:
        out.setdefault(name, {})[key] = value
    return out


def run(args: argparse.Namespace) -> int:
    """Run the comparison described by ``args``; returns the exit code (warnings on stderr, as every command's)."""
    import sys

    from flatmpc.compare import compare
    from flatmpc.controllers.registry import controller_names
    from flatmpc.errors import UnknownOptionError

    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    if not names:
        from flatmpc.cli._args import UsageError

        raise UsageError(f"--controllers names no controller (received {args.controllers!r}); give at least one, "
                         f"e.g. --controllers {_DEFAULT}.")
    for n in names:  # before any work: a typo costs nothing
        if n not in controller_names():
            raise UnknownOptionError("controller", n, controller_names())
    if args.out is not None:  # and an output folder that cannot be written
        from flatmpc.simulation.files import check_output_dir

        check_output_dir(args.out, "--out folder")
    base = None
    if args.setpoint is not None:  # the outputs --setpoint does not name keep the scenario's steps
        from flatmpc.model_loader import load_model

        base = getattr(load_model(args.model).select_scenario(args.scenario, "compare"), "reference", None)
    reference = setpoint_reference(args, None, base)  # compare() checks its outputs (exit 2) before any run
    check_sensor_choice(args.model, args.sensors)
    check_sensor_rate(args.model, args.scenario, 'compare', None, args.sensor_rate)
    res = compare(args.model, names, args.road, duration=args.duration, budget=args.budget, progress=print,
                  input_hold=args.input_hold, scenario=args.scenario, limits=args.limits, reference=reference,
                  estimator=args.estimator, sensors=args.sensors, sensor_rate=args.sensor_rate,
                  plant_parameters=args.plant_parameters, overrides=_overrides(args.overrides), x0=args.x0,
                  integrator=args.integrator, substeps=args.substeps)
    print(res.table())
    for r in res.runs:
        if (why := engine_note(r.name, r.result.metadata)) is not None:
            print(f"note: {why}")
        if (warn := r.result.metadata.get("controller_warning")) is not None:
            print(f"warning: {warn}", file=sys.stderr)
    if res.runs and (fast := estimator_bandwidth_warning(res.maps.system, res.runs[0].result.metadata,
                                                           res.Ts)) is not None:
        print(f"warning: {fast}", file=sys.stderr)
    for r in res.runs:
        if r.result.estimate is not None:
            for line in estimation_warnings(r.result, r.estimation, res.maps.system, r.name):
                print(line, file=sys.stderr)
    from flatmpc.cli._warnings import warning_lines
    from flatmpc.simulation.loop import WARNING_EVENTS

    for line in warning_lines((r.name, e.message) for r in res.runs for e in r.result.events
                              if e.kind in WARNING_EVENTS):
        print(line, file=sys.stderr)

    from flatmpc.cli._replaced import replaced_input_warning
    from flatmpc.controllers.registry import fallback_warning, region_warning

    system = res.maps.system if res.maps is not None else None
    if system is None and res.runs:
        from flatmpc.model_loader import load_model

        system = load_model(args.model).system
    fell_back, replaced, left = [], [], []
    for r in res.runs:
        if (fb := fallback_warning(r.name, r.result.events, r.result.n_steps)) is not None:
            print(f"warning: {fb}", file=sys.stderr)
            fell_back.append(r.name)
        elif (rep := replaced_input_warning(r.name, r.result.events, r.result.n_steps)) is not None:
            print(f"warning: {rep}", file=sys.stderr)
            replaced.append(r.name)
        meta = r.result.metadata
        if not r.diverged and (lost := region_warning(r.name, system, r.result.x, meta.get("controller_terminal_cost"),
                                                      meta.get("controller_terminal_option"))) is not None:
            print(f"warning: {lost}", file=sys.stderr)  # the same rule as simulate's
            left.append(r.name)
    inputs = set(system.input_names) if system is not None else set()
    from flatmpc.limits import Limits

    resolved = Limits.resolve(system, res.limits) if system is not None and res.limits else None
    for name, (lo, hi) in res.limits.items():  # a soft limit many runs exceed: one note naming them
        if name in inputs:
            continue
        notes = {r.name: soft_limit_note(name, r.violations[name][0], r.result.n_steps, r.violations[name][1], lo,
                                         hi, res.limit_units.get(name, ""),
                                         flag=f"--set {r.name}.soft_penalty=L1,L2",
                                         saturated=resolved.saturated_beyond(name, r.result.x, r.result.u,
                                                                             r.result.q)[1] if resolved else 0,
                                         multi=len(inputs) > 1,
                                         takes_soft="controller_soft_penalty" in r.result.metadata)
                 for r in res.runs if name in r.violations}
        over = [n for n, t in notes.items() if t is not None]
        if over:
            text = notes[over[0]] or ""
            if len(over) > 1:
                text = text.replace(f"--set {over[0]}.soft_penalty", "--set <controller>.soft_penalty")
            print(f"note: {', '.join(over)}: {text}")
    if res.tracking:
        from flatmpc.metrics import tracking_table

        print(f"tracking {res.reference!r} (J weighs the error to it):")
        print(tracking_table(list(res.tracking)))
    if args.out is not None:
        paths = res.write(args.out, plots=not args.no_plots)
        print("wrote " + ", ".join(str(p) for p in paths))
    failed = [f"{r.name} diverged" for r in res.runs if r.diverged]
    # fell back: the table is kept, but the run was not the controller's own closed loop
    failed += [f"{n} fell back on more than 10 % of the steps" for n in fell_back]
    failed += [f"{n} applied a safe or last input instead of its own on more than 10 % of the steps" for n in replaced]
    failed += [f"{n} left the operating region" for n in left]
    failed += [f"{r.name} refused the configuration" for r in res.refused]
    if failed:
        sys.stdout.flush()
        print(f"flatmpc compare: error: {'; '.join(failed)} (the lines above say why); the table and the files "
              "hold every controller that ran.", file=sys.stderr)
        return 1
    return 0
