"""``flatmpc plan``: a rest-to-rest flat trajectory between two points, its limits, CSV and plot.

Example::

    flatmpc plan two_tank --from h2=10 --to h2=15 --T 120 --out plans/

plans y(t) from the ``--from`` to the ``--to`` point over ``--T`` seconds
(:func:`flatmpc.references.plan_point_to_point`: setpoints of every flat output, or values of
every state), maps it to the state and input through the flatness maps, prints the planned
extremes and every state or input that leaves its physical limit (``Signal.limits``, the
model scenario's ``limits``, ``--limit NAME=LO:HI`` as in ``simulate``) or its verification
range (``Signal.range``): signal, first time, worst value, which bound; and with ``--out DIR``
writes ``DIR/<model>_plan.csv`` (columns t, the flat coordinates, v, the states, the inputs; one
row per sample) and ``DIR/<model>_plan.png``.
Exit codes: 0 planned (also when it leaves a limit: the report says where), 2 bad input (an
unknown output or state, NaN, T <= 0, a point outside the verification box, an unknown model,
more ``--points`` than memory holds: refused before any work), 1 an output that cannot be
written.
"""

from __future__ import annotations

import argparse

from flatmpc.cli._args import LimitAction, limit_spec, name_value, positive_float, positive_int

__all__ = ["HELP", "configure", "run"]

HELP = "plan a rest-to-rest flat trajectory between two points; print the limits it leaves, write CSV and PNG"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``plan`` arguments to ``parser``."""
    parser.add_argument("model", help="bundled model name or model .py")
    parser.add_argument("--from", dest="start", type=name_value, action="append", required=True,
                        metavar="NAME=VALUE", help="start point: every flat output (at rest) or every state; repeat")
    parser.add_argument("--to", dest="end", type=name_value, action="append", required=True,
                        metavar="NAME=VALUE", help="end point, as --from")
    parser.add_argument("--T", dest="T", type=positive_float, required=True, help="duration of the motion [s] (> 0)")
    parser.add_argument("--t0", type=float, default=0.0, help="start time of the motion [s] (default 0)")
    parser.add_argument("--points", type=positive_int, default=201, help="samples over the motion (default 201)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="write <model>_plan.csv and <model>_plan.png into DIR")
    parser.add_argument("--limit", dest="limits", type=limit_spec, action=LimitAction, default=None,
                        metavar="NAME=LO:HI",
                        help="limit of a state or input the plan is checked against (over the model's declared "
                        "and scenario limits), e.g. u=0:30; repeatable")


def _point(pairs: list[tuple[str, float]], flag: str) -> dict[str, float]:
    from flatmpc.errors import ConfigurationError

    out: dict[str, float] = {}
    for k, v in pairs:
        if k in out:
            raise ConfigurationError(f"{flag} {k}=... given twice; give each name once.")
        out[k] = v
    return out


def _plan_figure(t, Z, X, U, maps, limits):  # arrays (n, .), FlatnessMaps, name -> (lo, hi); a Figure
    """One panel per signal, each in its unit: the flat outputs (the plan), the states, the inputs and the
    quantities (the plan mapped through them, the disturbance at 0), each with its limits and range."""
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
        Q = np.array(qf(X.T, U.T, np.zeros((system.nd, n)), np.tile(system.p_default[:, None], (1, n))),
                     dtype=float).reshape(-1, n).T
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


def run(args: argparse.Namespace) -> int:
    """Plan, report and write as ``args`` say; returns the exit code."""
    from pathlib import Path

    import numpy as np

    from flatmpc.errors import FlatMPCError
    from flatmpc.flatness import derive_flatness
    from flatmpc.model_loader import load_model
    from flatmpc.references import plan_point_to_point
    from flatmpc.simulation.files import atomic_write_text, check_output_dir, check_output_file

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
        import sys

        print(f"flatmpc plan: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    maps = derive_flatness(loaded.system)
    try:
        plan = plan_point_to_point(maps, _point(args.start, "--from"), _point(args.end, "--to"), args.T, args.t0)
    except FlatMPCError as exc:  # bad input: a usage error
        import sys

        print(f"flatmpc plan: error: {' '.join(str(exc).split())} (--from is the planner's start, --to its end)",
              file=sys.stderr)
        return 2
    system = maps.system
    t = np.linspace(plan.t_start, plan.t_end, args.points)
    Z, V = plan.flat(t)
    X, U = plan.state_input(t)
    print(f"{loaded.name}: {plan!r}")
    for sig, col in [*zip(system.states, X.T, strict=True), *zip(system.inputs, U.T, strict=True)]:
        lim = declared.get(sig.name)
        print(f"  {sig.name:12s} planned [{np.min(col):.5g}, {np.max(col):.5g}] {sig.unit}   "
              f"range [{sig.range[0]:g}, {sig.range[1]:g}]" + (f"   limits [{lim[0]:g}, {lim[1]:g}]" if lim else ""))
    for j, n in enumerate(maps.v_names):
        print(f"  {n:12s} peak |v| {np.max(np.abs(V[:, j])):.5g}")
    violations = plan.check(scenario=scenario, n_per_motion=max(args.points, 2))
    if violations:
        print(f"the plan leaves {len(violations)} limit(s):")
        for v in violations:
            print(f"  {v}")
    else:
        print("the plan stays inside every state's and input's limits and declared range")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        cols = ["t", *maps.z_names, *maps.v_names, *system.state_names, *system.input_names]
        data = np.column_stack([t, Z, V, X, U])
        lines = [",".join(cols)] + [",".join(f"{x:.17g}" for x in row) for row in data]
        csv = atomic_write_text(out / f"{loaded.name}_plan.csv", "\n".join(lines) + "\n")
        png = out / f"{loaded.name}_plan.png"
        from flatmpc.plotting.style import save

        save(_plan_figure(t, Z, X, U, maps, dict(declared)), png)
        print(f"wrote {csv}, {png}")
    return 0
