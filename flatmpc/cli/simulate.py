"""``flatmpc simulate``: one closed-loop run of a controller over a road, metrics and result files.

Example::

    flatmpc simulate --model quarter_car --controller dfff --road paper --out results/

builds the model's scenario (sample time, duration, weights, initial state), the controller from
the registry (:mod:`flatmpc.controllers.registry`), the road (:func:`flatmpc.roads.make_road`),
simulates, prints the metrics table and, with ``--out DIR``, writes
``DIR/<model>_<controller>_<road>.npz``, ``.csv`` and the CSV's ``.json`` sidecar; ``--plot FILE``
saves the trajectories as PNG (:func:`flatmpc.plotting.plot_runs`). A ``--road`` other than the
scenario's without ``--duration`` runs the road's natural length (its events plus 2.5 s) and says
so in a ``note:`` line. Exit codes: 0
success, 1 a diverging run (the truncated log is still written with ``--out``) or a run whose
controller fell back, or applied a safe or last input instead of its own (a singular decoupling
matrix, a non-finite input), on more than ``FALLBACK_WARN_SHARE`` (10 %) of its steps (the table and files
are still written: the run is not the controller's closed loop) or whose state left its range by more
than the range's width (a pendulum that fell, a reactor that ran away: the operating point is lost
although the state stays inside the divergence limit), 2 an unknown
model, controller, road, solver or option (the message lists the valid names), or a bad
``--setpoint``.

``--setpoint h2=10@0,15@20`` replaces the scenario's reference (:mod:`flatmpc.references`) with
level steps (the outputs it does not name keep a scenario setpoint's steps; ``--transition 120`` plans each
step as a 120 s motion); the tracking error of each flat output (peak, RMS, settling time to 2 % of the last
step) is printed after the metrics.
"""

from __future__ import annotations

import argparse
import re

from flatmpc.cli._args import (
    UsageError,
    add_estimator_arguments,
    add_plant_arguments,
    add_scenario_arguments,
    add_setpoint_arguments,
    add_x0_argument,
    assignment,
    engine_note,
    engine_words,
    plant_note,
    positive_float,
    positive_int,
    setpoint_reference,
)
from flatmpc.cli._estimation import (
    check_sensor_choice,
    check_sensor_rate,
    estimate_warning,
    estimation_warnings,
    estimator_bandwidth_warning,
)
from flatmpc.cli._limits import offset_note, soft_limit_note

__all__ = ["HELP", "configure", "run"]

HELP = "simulate a controller in closed loop over a road and print the metrics"

_NO_MAPS = ("passive", "skyhook", "lqr")
"""Controllers that do not use the flatness maps (no derivation needed for them)."""






def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``simulate`` arguments to ``parser``."""
    parser.add_argument("--model", default="quarter_car", help="bundled model name or model .py (default quarter_car)")
    parser.add_argument("--controller", default="dfff", help="controller name (default dfff); see the registry")
    parser.add_argument("--road", default=None, help="road name (default: the scenario's road), e.g. paper, iso8608:C")
    add_scenario_arguments(parser)
    add_x0_argument(parser)
    add_plant_arguments(parser)
    parser.add_argument("--duration", type=positive_float, default=None, help="simulated time [s] (default: scenario)")
    parser.add_argument("--ts", type=positive_float, default=None, help="sample time [s] (default: scenario)")
    parser.add_argument(
        "--solver", default=None, help="QP/NLP solver, passed to the controller as solver=NAME (MPC controllers)"
    )
    parser.add_argument(
        "--input-hold", choices=("zoh", "inner_loop"), default=None,
        help="zoh: u held over Ts; inner_loop: v held, the input map evaluated at every RK4 stage "
        "(default: the scenario's)",
    )
    parser.add_argument(
        "--derivatives", choices=("analytic", "backward_difference"), default="analytic",
        help="road derivatives the controller sees: exact, or Euler differences as in the paper (default analytic)",
    )
    parser.add_argument("--integrator", choices=("rk4", "cvodes"), default="rk4", help="plant integrator (default rk4)")
    parser.add_argument("--substeps", type=positive_int, default=4, help="RK4 substeps per Ts (default 4)")
    parser.add_argument("--out", default=None, metavar="DIR", help="write the result as .npz and .csv into DIR")
    parser.add_argument("--plot", default=None, metavar="FILE",
                        help="save the trajectories as PNG: every quantity and input with its unit and limits, "
                        "the flat outputs and their setpoint / plan, the disturbance")
    add_setpoint_arguments(parser)
    add_estimator_arguments(parser)
    parser.add_argument("--set", dest="overrides", type=assignment, action="append", default=[], metavar="KEY=VALUE",
                        help="override an option of the controller (repeatable; those of its options class, e.g. "
                        "MPCDFOptions for mpc-df): --set prediction_hold=v --set Np=30")


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "road"


def run(args: argparse.Namespace) -> int:
    """Run the simulation described by ``args``; returns the exit code."""
    import sys
    import time
    from pathlib import Path

    import numpy as np

    from flatmpc.controllers.registry import controller_names
    from flatmpc.errors import DivergenceError, UnknownOptionError
    from flatmpc.experiment import Experiment

    if args.controller not in controller_names():
        raise UnknownOptionError("controller", args.controller, controller_names())
    if args.out is not None:  # every output target checked before any work
        from flatmpc.simulation.files import check_output_dir

        check_output_dir(args.out, "--out folder")
    if args.plot is not None:
        from flatmpc.simulation.files import check_output_file

        check_output_file(args.plot, "--plot file")
    check_sensor_choice(args.model, args.sensors)
    check_sensor_rate(args.model, args.scenario, 'simulate', args.ts, args.sensor_rate)
    exp = Experiment.from_model(
        args.model, road=args.road, duration=args.duration, Ts=args.ts, input_hold=args.input_hold,
        disturbance_derivatives=args.derivatives, integrator=args.integrator, substeps=args.substeps,
        scenario=args.scenario, limits=args.limits, estimator=args.estimator, sensors=args.sensors,
        sensor_rate=args.sensor_rate, plant_parameters=args.plant_parameters, x0=args.x0,
    )
    if (note := plant_note(exp.system, args.plant_parameters)) is not None:
        print(f"note: {note}")
    if exp.model.scenario is None:
        print(f"model {exp.model.name!r} defines no scenario(); using unit weights, Ts = {exp.scenario.Ts} s.")
    if args.road is not None and args.duration is None:  # another road: its natural length, said
        from flatmpc.compare import road_length

        exp, length_note = road_length(exp)
        if length_note is not None:
            print(f"note: {length_note}")
    loaded, road, Ts = exp.model, exp.disturbance, exp.scenario.Ts
    road_name = exp.road_name
    overrides: dict[str, object] = {} if args.solver is None else {"solver": args.solver}
    reference = exp.scenario.reference
    if args.setpoint is not None:
        from flatmpc.references import check_reference_in_box

        reference = setpoint_reference(args, None, exp.scenario.reference)  # unnamed outputs: the scenario's
        check_reference_in_box(reference, exp.maps)  # unknown/missing outputs, outside the box: exit 2, no work
        overrides["reference"] = reference
    elif args.transition is not None:
        raise UsageError("--transition applies to --setpoint steps; give --setpoint OUTPUT=V@T,... too.")
    elif reference is not None and exp.maps is not None:  # the scenario's own: where the maps have a value, no work
        from flatmpc.references import check_reference_in_box

        check_reference_in_box(reference, exp.maps, defined_only=True)
    overrides.update(dict(args.overrides))
    from flatmpc.compare.build import build_controller

    # every override is the user's (--set, --solver, --setpoint): a value the controller refuses exits 2
    controller = build_controller(exp, args.controller, overrides, given=overrides)
    hold = exp.options_for(controller).input_hold
    if args.input_hold is not None and hold != args.input_hold:
        raise UsageError(
            f"--input-hold {args.input_hold} holds the auxiliary input v of a flat controller, but "
            f"{args.controller!r} computes u itself; use --input-hold zoh (or leave it out) for it."
        )
    stem = f"{_slug(loaded.name)}_{_slug(args.controller)}_{_slug(getattr(road, 'name', road_name))}"
    out = Path(args.out) if args.out is not None else None
    if out is not None:
        from flatmpc.simulation.files import check_output_file

        for name in (stem, f"{stem}_diverged"):
            for suffix in (".npz", ".csv", ".json"):
                check_output_file(out / f"{name}{suffix}", "result file")

    from flatmpc.compare.build import check_run_fits

    check_run_fits(exp, controller)  # a duration whose logs cannot fit: exit 2 before any step
    t0 = time.perf_counter()
    try:
        # a long run says where it is (stderr: stdout keeps the report)
        result = exp.run(controller, progress=lambda r: print(f"  {r.line(args.controller)}", file=sys.stderr,
                                                                 flush=True))
    except DivergenceError as exc:
        if exc.result is not None and (lost := estimate_warning(exc.result, exp.system)) is not None:
            print(f"warning: {lost}", file=sys.stderr)
        if out is not None and exc.result is not None:
            out.mkdir(parents=True, exist_ok=True)
            for suffix in (".npz", ".csv"):
                exc.result.save(out / f"{stem}_diverged{suffix}")
            print(f"wrote the log up to the divergence to {out / (stem + '_diverged')}.npz/.csv")
        raise
    wall = time.perf_counter() - t0
    from flatmpc.simulation.loop import WARNING_EVENTS

    for e in result.events:
        if e.kind in WARNING_EVENTS:
            print(f"warning: {e.message}", file=sys.stderr)
    from flatmpc.cli._replaced import replaced_input_warning
    from flatmpc.controllers.registry import fallback_warning

    fb = (fallback_warning(controller.name, result.events, result.n_steps)
          or replaced_input_warning(controller.name, result.events, result.n_steps))
    if fb is not None:
        print(f"warning: {fb}", file=sys.stderr)

    st = result.step_time
    driven = f"over road {getattr(road, 'name', road_name)!r}" if exp.system.nd else "(no disturbance input)"
    kinds: dict[str, int] = {}
    for e in result.events:  # how many of each kind, so that 376 events can be read as 376 saturations
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    said = ", ".join(f"{k} {n}" for k, n in kinds.items())
    print(
        f"{loaded.name}: {controller.name} {driven}, "
        f"{result.duration:g} s ({result.n_steps} steps of {Ts:g} s), input hold {hold}, "
        f"integrator {args.integrator}, initial state {exp.scenario.initial_state}; wall {wall:.3f} s; "
        f"controller step median {np.median(st) * 1e6:.1f} us, "
        f"max {np.max(st) * 1e6:.1f} us{engine_words(result.metadata)}; events {len(result.events)}"
        + (f" ({said})" if said else "")
    )
    if (why := engine_note(controller.name, result.metadata)) is not None:
        print(f"note: {why}")
    if (warn := result.metadata.get("controller_warning")) is not None:
        print(f"warning: {warn}", file=sys.stderr)
    from flatmpc.metrics import compute_metrics, metrics_table

    print(metrics_table([(controller.name, compute_metrics(result))]))
    for line in _limit_lines(exp, result, getattr(getattr(controller, "options", None), "soft_penalty", None)):
        print(line)
    if result.estimate is not None and result.n_steps:
        from flatmpc.estimation import estimation_metrics
        from flatmpc.estimation.metrics import estimation_table

        sens = exp.options.sensors
        print(f"estimator {result.estimate.kind} on {', '.join(sens.names)} at {sens.sample_rate(Ts):g} Hz "
              f"({result.metadata.get('estimator_eval')}):")
        em = estimation_metrics(result)
        print(estimation_table([(controller.name, em)]))
        if (fast := estimator_bandwidth_warning(loaded.system, result.metadata, Ts)) is not None:
            print(f"warning: {fast}", file=sys.stderr)
        for line in estimation_warnings(result, em, loaded.system):
            print(line, file=sys.stderr)
    if reference is not None:
        from flatmpc.metrics import tracking_metrics, tracking_table

        print(f"tracking {reference!r}:")
        tm = tracking_metrics(result, reference, exp.maps)
        print(tracking_table([(controller.name, tm)]))
        if (off := offset_note(tm, bool(exp.scenario.plant_parameters), exp.system,
                               result.estimate is not None)) is not None:
            print(f"note: {off}")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        written = [result.save(out / f"{stem}{suffix}") for suffix in (".npz", ".csv")]
        print("wrote " + ", ".join(str(p) for p in [*written, (out / stem).with_suffix(".json")]))
    if args.plot is not None:
        from flatmpc.plotting import plot_runs

        maps = None if args.controller in _NO_MAPS and reference is None else exp.maps
        png = plot_runs([(controller.name, result)], args.plot, maps=maps, reference=reference,
                        limits=exp.limits.names, profile=getattr(road, "name", road_name))
        print(f"wrote {png}")
    if fb is not None:  # the log and the table are kept, but this is not a run of the controller
        print(f"flatmpc simulate: error: {fb} The run is reported and saved, but it failed.", file=sys.stderr)
        return 1
    from flatmpc.controllers.registry import region_warning

    lost = region_warning(controller.name, loaded.system, result.x, result.metadata.get("controller_terminal_cost"),
                          result.metadata.get("controller_terminal_option"))
    if lost is not None:
        print(f"flatmpc simulate: error: {lost}. The run is reported and saved, but it failed.", file=sys.stderr)
        return 1
    return 0


def _limit_lines(exp: object, result: object, penalty: object = None) -> list[str]:
    """One line per limit of the run (input hard, state or quantity soft): samples beyond it, largest excess; a note
    on a soft limit exceeded on many samples (``penalty``: the controller's soft_penalty, named in it)."""
    lim = exp.limits  # type: ignore[attr-defined]
    if not lim.names or not len(result.u):  # type: ignore[attr-defined]
        return []
    system = exp.system  # type: ignore[attr-defined]
    units = {s.name: s.unit for s in (*system.states, *system.inputs)}
    units.update({q.name: q.unit for q in system.quantities})
    viol = lim.violations(result.x, result.u, result.q)  # type: ignore[attr-defined]
    out, notes = [], []
    n = len(result.u)  # type: ignore[attr-defined]
    for name, (count, excess) in viol.items():
        lo, hi = lim.names[name]
        unit = units.get(name, "")
        kind = "hard" if name in system.input_names else "soft"
        out.append(f"limit {name} in [{lo:g}, {hi:g}] {unit} ({kind}): {count} of {n} samples "
                   f"beyond it, largest excess {excess:.4g} {unit}")
        held = lim.saturated_beyond(name, result.x, result.u, result.q)[1] if kind == "soft" else 0  # type: ignore[attr-defined]
        if kind == "soft" and (note := soft_limit_note(name, count, n, excess, lo, hi, unit, penalty,
                                                       saturated=held, multi=system.nu > 1,
                                                       takes_soft=penalty is not None)) is not None:
            notes.append(f"note: {note}")
    return out + notes
