"""``flatmpc export MODEL --out DIR``: MPC-DF as a self-contained C library.

Example::

    flatmpc export quarter_car --out build/quarter_car
    make -C build/quarter_car test bench

builds the model's MPC-DF controller from its scenario (``--scenario NAME``: a named scenario of
the model file, as for the other commands; default ``scenario()``) as ``--controller mpc-df`` (the
paper's disturbance model, default) or ``mpc-df-preview`` (``--set KEY=VALUE`` overrides an
MPCDFOptions field, e.g. ``--set v_max=0.001 --set v_min=-0.001``), writes the C sources, header, Makefile and
CMakeLists into DIR (:mod:`flatmpc.export`), simulates the Python controller over the scenario
and writes that closed-loop run as ``DIR/replay.bin`` (``--no-replay`` skips it), which
``make test`` replays and ``make bench`` times. ``--check`` also compiles the library and
replays the run through it here (needs a C compiler), printing the largest differences and how
many steps took the QP path, the unconstrained path and the fallback, and had an active v bound.
A replay with no QP step (a run at rest, or a plan that never reaches the box) did not test the
C box-QP solver: a warning line says so and how to get QP steps; ``--require-qp`` makes it a
failed check (exit 1).
A scenario with limits (input limits, soft or hard state limits: QP rows, e.g.
``flatmpc export quarter_car --scenario highway_bump --out DIR``) exports MPC-DF's C step with rows
(:mod:`flatmpc.cgen.render_rows`; for a nonlinear state map the nonlinear-map step with rows,
:mod:`flatmpc.cgen.render_nonlinear`); its replay carries the whole plan per step and ``--check`` compares
u and the plan. Every replay is recorded from the Python step (``engine="python"``, the reference
implementation, unless ``--set engine=...`` says otherwise).
Exit codes: 0 success, 1 a failed check, an unsupported controller (a configuration with rows the C
step with rows does not take: the message names it) or a C source over the size cap (``FLATMPC_MAX_C_MB``, the
estimate is checked before anything is written), 2 an unknown model, scenario, controller or
option, or ``--require-qp`` without ``--check``. The files are written into a temporary folder
and moved into DIR only when all of them were written.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from flatmpc.cli._args import UsageError, add_setpoint_arguments, add_x0_argument, positive_float, setpoint_reference
from flatmpc.cli._args import assignment as _assignment

if TYPE_CHECKING:
    from flatmpc.export.replay import ReplayComparison

__all__ = ["HELP", "configure", "run"]

HELP = "write the MPC-DF controller of a model as a self-contained C library (init/step/reset)"

CONTROLLERS = ("mpc-df", "mpc-df-preview")
"""The registry's controllers that can be exported."""


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``export`` arguments to ``parser``."""
    parser.add_argument("model", metavar="MODEL", help="bundled model name (e.g. quarter_car) or path to a model .py")
    parser.add_argument("--scenario", default=None, metavar="NAME",
                        help="a named scenario of the model file (its scenarios()); default: scenario()")
    parser.add_argument("--controller", default="mpc-df", metavar="NAME",
                        help=f"the controller to export: {', '.join(CONTROLLERS)} (default mpc-df)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory of the C library")
    parser.add_argument("--set", dest="overrides", type=_assignment, action="append", default=[], metavar="KEY=VALUE",
                        help="override an MPCDFOptions field (repeatable), e.g. --set v_max=0.001")
    parser.add_argument("--duration", type=positive_float, default=None,
                        help="length of the recorded closed-loop run [s] (default: the scenario's)")
    add_x0_argument(parser)  # the recorded run's start
    add_setpoint_arguments(parser)  # the reference the exported step tracks (data, or a run-time input when it moves)
    parser.add_argument("--no-replay", action="store_true", help="do not simulate or write replay.bin")
    parser.add_argument("--check", action="store_true",
                        help="compile the library and replay the recorded run through it (needs a C compiler)")
    parser.add_argument("--require-qp", action="store_true",
                        help="with --check: fail (exit 1) when the replay solved no QP (only unconstrained steps)")


def run(args: argparse.Namespace) -> int:
    """Export the controller described by ``args``; returns the exit code."""
    from flatmpc.errors import ConfigurationError, UnknownOptionError
    from flatmpc.experiment import Experiment
    from flatmpc.export import build_program, compiler_or_reason, export_mpc_df, has_rows, run_program

    if args.controller not in CONTROLLERS:
        raise UnknownOptionError("export controller", args.controller, CONTROLLERS)
    if args.require_qp and not args.check:
        raise UsageError("--require-qp applies to the replay of --check, which was not asked for; add --check "
                         "(needs a C compiler) or drop --require-qp.")
    if args.check and args.no_replay:
        raise UsageError("flatmpc export --check replays the recorded run; drop --no-replay (or --check).")
    overrides = dict(args.overrides)
    given = tuple(overrides)
    # The replay reference solves the QP exactly (DAQP, active set); the solver does not enter the C.
    overrides.setdefault("solver", "daqp")
    # The replay's reference is the Python step, the implementation every C step is tested against (and the
    # controller's own C step would be compiled for nothing: the export writes its own)
    overrides.setdefault("engine", "python")
    exp = Experiment.from_model(args.model, duration=args.duration, scenario=args.scenario, x0=args.x0,
                                command="export")
    reference = setpoint_reference(args, exp.maps, exp.scenario.reference)  # checked against the box, no work
    if reference is not None:  # the controller tracks it, and the recorded run is of that reference
        from dataclasses import replace

        overrides["reference"] = reference
        exp = replace(exp, scenario=replace(exp.scenario, reference=reference))
    from flatmpc.compare.build import build_controller

    controller = build_controller(exp, args.controller, overrides, given=given)  # a refused --set value: exit 2
    res = export_mpc_df(controller, args.out, experiment=None if args.no_replay else exp)
    d = res.data
    print(f"wrote {d.tag} ({d.name} of {d.system_name}: nx = {d.nx}, nu = {d.nu}, n_dbar = {d.n_dbar}, "
          f"Np = {d.Np}, {'linear' if d.linear else 'nonlinear'} state map) to {res.out_dir}/: "
          + ", ".join(_listing(res.files, res.out_dir)))
    for note in d.notes:
        print(f"note: {note}")
    if res.recording is not None:
        r = controller
        print(f"replay.bin: {res.recording.n_steps} steps of the Python controller ({r.n_qp} QP solves, "
              f"unconstrained path on {r.n_unconstrained}, fallbacks {r.n_fallbacks})")
        import numpy as np

        at_rest = not (np.any(np.asarray(res.recording.u) != 0) or np.any(np.asarray(res.recording.v) != 0))
        if at_rest and not args.check:  # --check says it below, with what to do about the QP
            print("warning: the recorded run is at rest (u = v = 0 at every step), so its replay checks nothing; "
                  "record one with a disturbance or an initial offset (--x0 NAME=VALUE, or --scenario NAME with "
                  "x0 or a road)")
    if args.no_replay:  # make test and make bench read replay.bin, which was not written
        print(f"build: make -C {res.out_dir}   (no replay.bin: make test and make bench need an export without "
              "--no-replay)")
    else:
        print(f"build: make -C {res.out_dir}   (test: make -C {res.out_dir} test, timing: make -C {res.out_dir} bench)")
    if not args.check:
        return 0
    if res.recording is None:
        raise ConfigurationError("flatmpc export --check: the export recorded no run to replay.")
    cc, why = compiler_or_reason()
    if cc is None:
        print(f"--check skipped: {why}")
        return 1
    # the library and the test program are compiled here, silently otherwise: 5-20 s on a loaded 2-core host
    print(f"--check: compiling the exported library with {cc[0]} and replaying {res.recording.n_steps} steps through "
          "it (ctypes), then the C test program ...", flush=True)
    if has_rows(controller):
        return _check_rows(res, controller)
    from flatmpc.export import compare, load_library
    from flatmpc.export.cgen import double_tolerance

    cmp = compare(load_library(res), res.recording)
    print(f"ctypes replay: max |u_C - u_py| = {cmp.max_abs_du:.3g}, max |v_C - v_py| / max(v_scale, |v_py|) = "
          f"{cmp.max_rel_dv:.3g}, QP on {cmp.n_qp_steps} steps, max QP iterations "
          f"{int(cmp.qp_iterations.max(initial=0))}")
    tol = double_tolerance(d)  # as make test: 1e-9, or 10 eps cond(Hs) for a worse-conditioned QP
    print(f"replay coverage: {cmp.coverage()}")
    if cmp.n_qp_steps == 0:
        print(f"warning: {_no_qp_hint(cmp, res.recording.v, d.v_hi[: d.nu], d.v_lo[: d.nu])}")
    code, out = run_program(build_program(res.out_dir, d.tag, "test"), str(res.files["replay"]), tol, tol)
    # the harness's own at-rest warning repeats the one above
    rest = "warning: the recorded run is at rest"
    print("\n".join(line for line in out.strip().splitlines() if not line.startswith(rest)))
    if args.require_qp and cmp.n_qp_steps == 0:
        print("FAIL: --require-qp: the replay solved no QP")
        return 1
    return 0 if code == 0 else 1


def _listing(files: dict, out_dir: object) -> list[str]:
    """The written files' names, a subfolder as one entry (``daqp/ (28 files)``)."""
    from pathlib import Path

    names = sorted(str(Path(p).relative_to(Path(str(out_dir)))) for p in files.values())
    top = [n for n in names if "/" not in n]
    subs: dict[str, int] = {}
    for n in names:
        if "/" in n:
            subs[n.split("/", 1)[0]] = subs.get(n.split("/", 1)[0], 0) + 1
    return top + [f"{d}/ ({k} files)" for d, k in sorted(subs.items())]


def _check_rows(res: object, controller: object = None) -> int:
    """``--check`` of an export of the step with rows: the ctypes replay, then the C test program; a failed
    replay names the recorded steps where the Python controller left its QP path (``singular`` and ``fallback``
    events), which the C step handles otherwise (the notes above)."""
    from flatmpc.cgen.render_rows import plan_tolerance, rows_tolerance
    from flatmpc.export import build_program, compare_rows, load_library, run_program

    d = res.data  # type: ignore[attr-defined]
    lib = load_library(res)  # type: ignore[arg-type]
    cmp = compare_rows(lib, res.recording)  # type: ignore[attr-defined]
    lib.close()
    print(f"ctypes replay: max |u_C - u_py| / max(1, |u_py|) = {cmp.max_rel_u:.3g}, max |V_C - V_py| / "
          f"max(Dv, |V_py|) = {cmp.max_rel_plan:.3g}, status mismatches {cmp.n_status_mismatches}")
    print(f"replay coverage: {cmp.coverage()}")
    tol, why = rows_tolerance(d)
    tol_plan, why_plan = plan_tolerance(d)
    if tol_plan != tol:
        print(f"tolerances: u {tol} ({why}), the plan {tol_plan}: {why_plan}")
    else:  # the test's tolerance, and why it is what it is (1e-9, or the conditioning bound above it)
        print(f"tolerance: u and the plan {tol} ({why})")
    code, out = run_program(build_program(res.out_dir, d.tag, "test"), str(res.files["replay"]), tol, tol_plan)  # type: ignore[attr-defined]
    print(out.strip())
    if code != 0 and (hint := _python_fallback_hint(controller)) is not None:
        print(hint)
    if code != 0 and (hint := _iteration_tolerance_hint(d, cmp)) is not None:
        print(hint)
    return 0 if code == 0 else 1


def _iteration_tolerance_hint(data: object, cmp: object) -> str | None:
    """The line that says a nonlinear export's replay differs by less than the iterations' stopping tolerance
    (the C and the Python step may stop at iterates that differ by rounding), or None."""
    reals = getattr(data, "reals", None)
    if reals is None or "lin_tol" not in reals:
        return None
    lin_tol = float(reals["lin_tol"])
    worst = max(float(cmp.max_rel_u), float(cmp.max_rel_plan))  # type: ignore[attr-defined]
    if not worst <= lin_tol:
        return None
    return (f"note: the replay differs by {worst:.3g} (relative), within the iterations' stopping tolerance "
            f"linearization_tol = {lin_tol:g}: the iterations along the plan stop where the plan moves by less than "
            "that, and the C and the Python step can stop at iterates that differ by rounding (both within the "
            "tolerance of the same fixed point). Export with a tighter one (--set linearization_tol=1e-6, more QP "
            "solves per step) to check the kernel to 1e-9.")


def _python_fallback_hint(controller: object) -> str | None:
    """The line that names the recorded run's ``singular`` / ``fallback`` steps of the Python controller, or None."""
    events = [e for e in getattr(controller, "events", ()) if e.kind in ("singular", "fallback")]
    if not events:
        return None
    steps = sorted({e.step for e in events})
    shown = ", ".join(str(k) for k in steps[:8]) + (f" and {len(steps) - 8} more" if len(steps) > 8 else "")
    first = events[0]
    return (f"note: the recorded Python run left its QP path on step(s) {shown} (step {first.step}, {first.kind}: "
            f"{first.message}); the C step may handle those steps otherwise (see the notes above), so a mismatch "
            "on them can be that difference: compare the step the replay names with these, or start the scenario "
            "away from them (x0) to check the rest.")


def _no_qp_hint(cmp: ReplayComparison, v: object, v_hi: object, v_lo: object) -> str:
    """The warning of a replay (a ReplayComparison) that solved no QP, with how to get QP steps."""
    import numpy as np

    vmax = np.max(np.abs(np.asarray(v, dtype=float)), axis=0) if np.size(v) else np.zeros(np.size(v_hi))
    head = (f"the replay exercised no QP step ({cmp.n_unconstrained_steps} unconstrained, {cmp.n_fallback_steps} "
            "fallback), so --check did not test the C box-QP solver")
    if not np.any(vmax > 0):
        return (f"{head}; the run is at rest (v = 0 on every step): start it away from rest or add a disturbance "
                "(--x0 NAME=VALUE, or a model scenario with x0 or a road, --scenario NAME), then tighten the v bounds "
                "if needed.")
    half = ", ".join(f"{0.5 * m:.3g}" for m in vmax)
    bounds = ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(np.asarray(v_lo), np.asarray(v_hi), strict=True))
    sets = (f"--set v_max={0.5 * vmax[0]:.3g} --set v_min={-0.5 * vmax[0]:.3g}" if vmax.size == 1 else
            f"--set v_max=({half},) --set v_min=({', '.join(f'{-0.5 * m:.3g}' for m in vmax)},)")
    return (f"{head}; the run's max |v| per input is {', '.join(f'{m:.3g}' for m in vmax)} inside the v bounds "
            f"{bounds}: tighten them below it (e.g. {sets}) or add a disturbance (--scenario NAME); --require-qp makes "
            "this a failure.")
