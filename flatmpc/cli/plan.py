"""``flatmpc plan``: a flat trajectory between two points, its limits, CSV and plot.

Examples::

    flatmpc plan two_tank --from h2=10 --to h2=15 --T 120 --out plans/
    flatmpc plan two_tank --from h2=10 --to h2=15 --T 120 --optimal --limit pump_flow=0:20
    flatmpc plan two_tank --from h2=10 --to h2=15 --min-time

plans y(t) from the ``--from`` to the ``--to`` point over ``--T`` seconds. Points are setpoints
of every flat output (at rest; a derivative such as ``h2_d1=0.01`` may be named too) or values
of every state, optionally with every input (``--from x1=0 --from x2=0 --from u=0``, or
``--start-input`` / ``--end-input``); an end in motion needs ``--after continue`` (the flat
chain continues with the last v) or ``--after end`` (the plan ends at T). Without ``--optimal``
the plan is the polynomial of :func:`flatmpc.references.plan_point_to_point`; with ``--optimal``
the least-cost plan within every limit (:func:`flatmpc.references.plan_optimal`: the model
scenario's weights, or ``--cost effort`` for the integral of v^2; ``--basis``,
``--coefficients``); with ``--min-time`` the shortest plan within every limit
(:func:`flatmpc.references.plan_minimum_time`), its T and the limit that binds, with one
``searching:`` line per duration tried on stderr (a plan within every limit, the limit the closest
plan leaves and by how much, or why the solver stopped) and one when the dense check sends the
search again on a finer grid (the verdict comes from the lines after it). ``--optimal``
keeps the inputs continuous at rest ends and ``--min-time`` lets them step there (a bang-bang
optimum does), so ``--min-time``'s T can be shorter than the shortest ``--optimal`` plan;
``--free-end-inputs`` / ``--no-free-end-inputs`` choose for either. When no ``--optimal`` plan
over ``--T`` stays within the limits, the shortest T the message names plans with the same flags. The plan is
mapped to the state, input and quantities through the flatness maps; the command prints the
planned extremes and every state, input or quantity that leaves its physical limit
(``Signal.limits``, ``Quantity.limits``, the model scenario's ``limits``, ``--limit NAME=LO:HI``
as in ``simulate``) or its verification range (``Signal.range``): signal, first time, worst
value, which bound; and with ``--out DIR`` writes ``DIR/<model>_plan.csv`` (columns t, the flat
coordinates, v, the states, the inputs; one row per sample) and ``DIR/<model>_plan.png``.
Exit codes: 0 planned (also when it leaves a declared limit: the report says where), 2 bad input
(an unknown output or state, NaN, T <= 0, a point outside the verification box, an unknown model,
more ``--points`` than memory holds: refused before any work; a plan whose states the maps cannot
give, too fast a motion, or one that leaves a ``--limit`` given here, or no ``--optimal`` plan
within the limits: one line naming the limit and the shortest feasible T), 1 an output that
cannot be written.
"""

from __future__ import annotations

import argparse
import sys

from flatmpc.cli._args import NamedValuesAction, limit_spec, name_value, positive_float, positive_int

__all__ = ["HELP", "configure", "run"]

HELP = ("plan a flat trajectory between two points (polynomial, optimal under limits, or minimum time); print the "
        "limits it leaves, write CSV and PNG")


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``plan`` arguments to ``parser``."""
    parser.add_argument("model", help="bundled model name or model .py")
    parser.add_argument("--from", dest="start", type=name_value, action="append", required=True,
                        metavar="NAME=VALUE", help="start point: every flat output (at rest) or every state; repeat")
    parser.add_argument("--to", dest="end", type=name_value, action="append", required=True,
                        metavar="NAME=VALUE", help="end point, as --from")
    parser.add_argument("--T", dest="T", type=positive_float, default=None,
                        help="duration of the motion [s] (> 0); not with --min-time")
    parser.add_argument("--t0", type=float, default=0.0, help="start time of the motion [s] (default 0)")
    parser.add_argument("--start-input", dest="start_input", type=name_value, action="append", default=None,
                        metavar="NAME=VALUE", help="input at the start (with a state --from): every input; repeat")
    parser.add_argument("--end-input", dest="end_input", type=name_value, action="append", default=None,
                        metavar="NAME=VALUE", help="input at the end (with a state --to): every input; repeat")
    parser.add_argument("--after", choices=("hold", "continue", "end"), default="hold",
                        help="what follows T: hold the end point (default; it must be at rest), continue the flat "
                        "chain with the last v, or end the plan")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--optimal", action="store_true",
                      help="the least-cost plan within every limit (one NLP, IPOPT)")
    mode.add_argument("--min-time", dest="min_time", action="store_true",
                      help="the shortest plan within every limit, and the limit that binds")
    parser.add_argument("--cost", choices=("scenario", "effort"), default="scenario",
                        help="with --optimal / --min-time: the scenario's weights (default) or the integral of v^2")
    parser.add_argument("--basis", choices=("bspline", "poly"), default="bspline",
                        help="with --optimal / --min-time: the flat outputs' basis (default bspline)")
    parser.add_argument("--coefficients", type=positive_int, default=20,
                        help="with --optimal / --min-time: basis coefficients per flat output (default 20)")
    parser.add_argument("--free-end-inputs", dest="free_end_inputs", action=argparse.BooleanOptionalAction,
                        default=None,
                        help="with --optimal / --min-time: let the inputs step at rest ends (free) or keep them "
                        "continuous there (--no-free-end-inputs); default continuous with --optimal, free with "
                        "--min-time (a bang-bang optimum steps), so --min-time's T can be below --optimal's shortest")
    parser.add_argument("--points", type=positive_int, default=201, help="samples over the motion (default 201)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="write <model>_plan.csv and <model>_plan.png into DIR")
    parser.add_argument("--limit", dest="limits", type=limit_spec, action=NamedValuesAction, default=None,
                        metavar="NAME=LO:HI",
                        help="limit of a state, input or quantity the plan is checked against (over the model's "
                        "declared and scenario limits; enforced with --optimal / --min-time), e.g. u=0:30; "
                        "repeatable")
    parser.add_argument("--disturbance", dest="disturbance", type=name_value, action="append", default=None,
                        metavar="NAME=VALUE",
                        help="plan at this constant disturbance (its derivatives zero), in its unit, e.g. "
                        "Q_leak=300; repeatable; the others are 0 (default: every disturbance 0)")


def _dbar(args: argparse.Namespace, maps):  # (n_dbar,) held constant: the named disturbances, derivatives 0
    import numpy as np

    from flatmpc.errors import UnknownOptionError

    system = maps.system
    given = _point(args.disturbance or [], "--disturbance")
    for k in given:
        if k not in system.disturbance_names:
            raise UnknownOptionError("disturbance in --disturbance", k, system.disturbance_names)
    dbar = np.zeros(maps.n_dbar)
    if maps.n_dbar:  # derivative-major: [d; d'; ...], d the system's disturbances
        dbar[: system.nd] = [given.get(n, 0.0) for n in system.disturbance_names]
    return dbar


def _point(pairs: list[tuple[str, float]], flag: str) -> dict[str, float]:
    from flatmpc.errors import ConfigurationError

    out: dict[str, float] = {}
    for k, v in pairs:
        if k in out:
            raise ConfigurationError(f"{flag} {k}=... given twice; give each name once.")
        out[k] = v
    return out


def _plan_figure(t, Z, X, U, maps, limits, d=None):  # arrays (n, .), FlatnessMaps, name -> (lo, hi), d (nd,)
    """One panel per signal, each in its unit: the flat outputs (the plan), the states, the inputs and the
    quantities (the plan mapped through them at the planned constant disturbance d, zero when None), each with its
    limits and range."""
    import math

    import numpy as np

    from flatmpc.metrics.tracking import _output_unit
    from flatmpc.plotting.style import axis_label, draw_limits, draw_range, draw_reference, pyplot
    from flatmpc.references.base import output_offsets

    system = maps.system
    n = t.size
    panels = []  # (label, y, is the plan, limits, range)
    units = {s.name: s.unit for s in system.states}
    state_of = {}
    for i, (c, name) in enumerate(zip(output_offsets(maps), system.output_names, strict=True)):
        unit = _output_unit(maps, i, units)
        panels.append((axis_label(name, unit), Z[:, c], True, limits.get(name), None))
        for j, s in enumerate(system.states):  # an output that is a state is drawn once, as the output
            if unit and s.unit == unit and np.allclose(X[:, j], Z[:, c], rtol=1e-9, atol=1e-12):
                state_of[s.name] = name
    for j, s in enumerate(system.states):
        if s.name not in state_of:
            panels.append((axis_label(s.name, s.unit), X[:, j], False, limits.get(s.name), s.range))
    for j, s in enumerate(system.inputs):
        panels.append((axis_label(s.name, s.unit), U[:, j], False, limits.get(s.name), s.range))
    if system.quantities:
        qf = system.quantities_function.map(n)
        d = np.zeros(system.nd) if d is None else np.asarray(d, dtype=float)
        D = np.tile(d[:, None], (1, n))
        Q = np.array(qf(X.T, U.T, D, np.tile(system.p_default[:, None], (1, n))), dtype=float).reshape(-1, n).T
        for j, q in enumerate(system.quantities):
            if any(np.array_equal(Q[:, j], U[:, k]) and q.unit == s.unit for k, s in enumerate(system.inputs)):
                continue  # an input under another name: drawn once
            if any(np.allclose(Q[:, j], Z[:, c], rtol=1e-9, atol=1e-12) for c in output_offsets(maps)):
                continue  # a flat output under another name: drawn as the plan
            panels.append((axis_label(q.name, q.unit), Q[:, j], False, limits.get(q.name), None))
    plt = pyplot()
    ncol = 2 if len(panels) > 3 else 1
    nrow = math.ceil(len(panels) / ncol)
    fig, axes = plt.subplots(nrow, ncol, sharex=True, figsize=(6.5 * ncol, 2.2 * nrow), squeeze=False)
    for ax, (label, y, is_plan, lim, rng) in zip(axes.flat, panels, strict=False):
        if is_plan:
            draw_reference(ax, t, y, "plan")
        else:
            ax.plot(t, y, lw=1.0, color="C0")
        if lim is not None:
            draw_limits(ax, *lim)
        if rng is not None:
            draw_range(ax, *rng)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[1]:
            ax.legend(loc="best", fontsize=7)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for c in range(ncol):
        rows = [r for r in range(nrow) if r * ncol + c < len(panels)]
        if rows:
            axes[rows[-1], c].set_xlabel("t [s]")
            axes[rows[-1], c].xaxis.set_tick_params(labelbottom=True)
    fig.suptitle(f"{system.name}: planned rest-to-rest motion and the signals it needs", fontsize=10)
    return fig


def _fail(message: str) -> int:
    import sys

    print(f"flatmpc plan: error: {' '.join(message.split())}", file=sys.stderr)
    return 2


def _make_plan(args: argparse.Namespace, maps, scenario):  # the FlatTrajectory the flags ask for
    from flatmpc.references import plan_minimum_time, plan_optimal, plan_point_to_point

    start, end = _point(args.start, "--from"), _point(args.end, "--to")
    ends = {"start_input": _point(args.start_input, "--start-input") if args.start_input else None,
            "end_input": _point(args.end_input, "--end-input") if args.end_input else None, "after": args.after,
            "dbar": _dbar(args, maps)}
    if not (args.optimal or args.min_time):
        return plan_point_to_point(maps, start, end, args.T, args.t0, **ends)
    opts = {"scenario": scenario, "basis": args.basis, "n_coefficients": args.coefficients,
            "cost": None if args.cost == "scenario" else _effort(maps)}
    if args.free_end_inputs is not None:
        opts["free_end_inputs"] = args.free_end_inputs
    if args.min_time:  # a bisection over T, one NLP per trial: 5-60 s measured, said before it starts
        print(f"note: --min-time searches T by bisection, one IPOPT NLP ({args.coefficients} coefficients per output) "
              "per trial duration; this takes from seconds to about a minute", file=sys.stderr, flush=True)
        return plan_minimum_time(maps, start, end, args.t0, **ends, **opts,
                                 progress=lambda line: print(f"  searching: {line}", file=sys.stderr, flush=True))
    return plan_optimal(maps, start, end, args.T, args.t0, **ends, **opts)


def _effort(maps):  # the integral of |v|^2 as a CostWeights-free callable
    return lambda x, u, v: (v.T @ v)


def _too_fast(plan, maps, scenario, args) -> str:
    """The message for a polynomial plan the maps have no state for, or that leaves a --limit."""
    from flatmpc.references import point_to_point_minimum_duration

    T_min = point_to_point_minimum_duration(
        maps, _point(args.start, "--from"), _point(args.end, "--to"), scenario=scenario, after=args.after,
        start_input=_point(args.start_input, "--start-input") if args.start_input else None,
        end_input=_point(args.end_input, "--end-input") if args.end_input else None, T_start=args.T,
        dbar=_dbar(args, maps))
    if T_min is None:
        return "no duration of the polynomial plan stays within every limit; try --min-time."
    return (f"the shortest polynomial plan within every limit and range takes T = {T_min:.4g} s (--T {T_min:.4g}); "
            "--min-time gives the shortest plan of any shape.")


def run(args: argparse.Namespace) -> int:
    """Plan, report and write as ``args`` say; returns the exit code."""
    from pathlib import Path

    import numpy as np

    from flatmpc.errors import FlatMPCError
    from flatmpc.flatness import derive_flatness
    from flatmpc.model_loader import load_model
    from flatmpc.simulation.files import atomic_write_text, check_output_dir, check_output_file

    if args.min_time and args.T is not None:
        return _fail("--min-time finds T itself; drop --T (or drop --min-time to plan over --T).")
    if not args.min_time and args.T is None:
        return _fail("give the duration --T SECONDS (or --min-time for the shortest plan within every limit).")
    out = Path(args.out) if args.out is not None else None
    loaded = load_model(args.model)
    if out is not None:
        check_output_dir(out, "--out folder")
        for suffix in (".csv", ".png"):
            check_output_file(out / f"{loaded.name}_plan{suffix}", "plan file")
    from flatmpc.experiment import default_scenario

    scenario = loaded.select_scenario(None, "plan") or default_scenario(loaded.system)
    if args.limits:  # as in simulate: --limit overrides the scenario's and the declared limits
        from dataclasses import replace

        scenario.resolve_limits(loaded.system, args.limits)  # unknown names fail before any work
        scenario = replace(scenario, limits={**scenario.limits, **dict(args.limits)})
    declared = scenario.resolve_limits(loaded.system).names
    from flatmpc.resources import check_fits

    system = loaded.system
    columns = 1 + 2 * system.nx + system.nu + system.nu * 2  # t, z, v, x, u and the planner's temporaries
    per_value = 8 * 4 + (25 if out is not None else 0)  # float64 arrays and their copies, CSV text
    try:
        check_fits(f"plan: --points {args.points}", args.points * columns * per_value,
                   "Give fewer --points (a few thousand resolve any motion the flatness maps can represent).")
    except FlatMPCError as exc:  # bad input: a usage error, refused before any work
        return _fail(str(exc))
    maps = derive_flatness(loaded.system)
    try:
        plan = _make_plan(args, maps, scenario)
    except FlatMPCError as exc:  # bad input, or no plan within the limits: a usage error
        text = " ".join(str(exc).split())
        return _fail(text if "--from" in text or "--disturbance" in text or args.optimal or args.min_time
                     else f"{text} (--from is the planner's start, --to its end)")
    system = maps.system
    t = np.linspace(plan.t_start, plan.t_end, args.points)
    Z, V = plan.flat(t)
    X, U = plan.state_input(t)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
        k = int(np.argmax(~(np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(U), axis=1))))
        return _fail(f"the plan over T = {plan.t_end - plan.t_start:g} s is too fast: from t = {t[k]:.4g} s no state "
                     "of the system has its flat coordinates (the flatness maps have no solution there, far outside "
                     f"the verification box); {_too_fast(plan, maps, scenario, args)}")
    from flatmpc.references.plan_limits import quantities_along

    dbar = _dbar(args, maps)
    Q = quantities_along(system, X, U, dbar, system.p_default)
    print(f"{loaded.name}: {plan!r}")
    if system.nd:
        held = ", ".join(f"{n} = {v:g} {s.unit}" for n, v, s in zip(system.disturbance_names, dbar[: system.nd],
                                                                     system.disturbances, strict=True))
        print(f"  planned at the constant disturbance {held}"
              + ("" if args.disturbance else " (--disturbance NAME=VALUE plans at another)"))
    if plan.report is not None:
        print(f"  {plan.report}")
    rows = [*zip(system.states, X.T, strict=True), *zip(system.inputs, U.T, strict=True),
            *zip(system.quantities, Q.T, strict=True)]
    for sig, col in rows:
        lim = declared.get(sig.name)
        rng = getattr(sig, "range", None)
        fin = col[np.isfinite(col)]  # the samples where the maps have a value (a singular point has none)
        span = f"[{np.min(fin):.5g}, {np.max(fin):.5g}]" if fin.size else "[no finite value]"
        print(f"  {sig.name:12s} planned {span} {sig.unit}"
              + (f"   range [{rng[0]:g}, {rng[1]:g}]" if rng is not None else "")
              + (f"   limits [{lim[0]:g}, {lim[1]:g}]" if lim else ""))
    for j, n in enumerate(maps.v_names):
        print(f"  {n:12s} peak |v| {np.max(np.abs(V[:, j])):.5g}")
    violations = plan.check(scenario=scenario, n_per_motion=max(args.points, 2))
    if violations:
        print(f"the plan leaves {len(violations)} limit(s):")
        for v in violations:
            print(f"  {v}")
    else:
        print("the plan stays inside every state's, input's and quantity's limits and declared range")
    from flatmpc.cli._plan_singular import crossing_message, singular_crossings

    for c in singular_crossings(plan, maps, t, X, U):
        j = system.input_names.index(c.input_name)
        print(f"warning: {crossing_message(c, (float(np.min(U[:, j])), float(np.max(U[:, j]))))}", file=sys.stderr)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        cols = ["t", *maps.z_names, *maps.v_names, *system.state_names, *system.input_names]
        data = np.column_stack([t, Z, V, X, U])
        lines = [",".join(cols)] + [",".join(f"{x:.17g}" for x in row) for row in data]
        csv = atomic_write_text(out / f"{loaded.name}_plan.csv", "\n".join(lines) + "\n")
        png = out / f"{loaded.name}_plan.png"
        from flatmpc.plotting.style import save

        save(_plan_figure(t, Z, X, U, maps, dict(declared), dbar[: system.nd]), png)
        print(f"wrote {csv}, {png}")
    given = [v for v in violations if v.signal in (args.limits or {}) and v.source == "limit"]
    if given:
        v = given[0]
        return _fail(f"the plan leaves --limit {v.signal}={v.lo:g}:{v.hi:g} (worst {v.value:.4g} {v.unit} at t = "
                     f"{v.t_worst:.4g} s); {_too_fast(plan, maps, scenario, args)} Or --optimal to plan within it.")
    return 0
