"""``flatmpc derive MODEL``: derive and print the flatness maps of a model.

MODEL is a bundled name (``quarter_car``) or the path of a model file
(``models/flexible_joint.py``). Prints :meth:`FlatnessMaps.summary` and exits 0; 1 when the
verification fails (with ``--strict``) or the system is not flat; 2 for an unknown model (the
dispatcher prints the bundled names).
"""

from __future__ import annotations

import argparse

from flatmpc.cli._args import positive_float, positive_int

__all__ = ["HELP", "configure", "run"]

HELP = "derive the flatness maps of a model and print their summary"






def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``derive`` arguments to ``parser``."""
    parser.add_argument("model", metavar="MODEL", help="bundled model name (e.g. quarter_car) or path to a model .py")
    parser.add_argument(
        "--samples",
        type=positive_int,
        default=None,
        metavar="N",
        help="Sobol points of the verification (default: 128 per box dimension, 1024 to 8192)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the verification samples (default 0)")
    parser.add_argument(
        "--tol",
        type=positive_float,
        default=1e-8,
        help="relative round-trip tolerance of the verification (default 1e-8)",
    )
    parser.add_argument(
        "--strict", action="store_true", help="exit 1 when the verification does not pass (default: report only)"
    )


def run(args: argparse.Namespace) -> int:
    """Load the model, derive its maps, print the summary; returns the exit code."""
    from flatmpc.flatness import derive_flatness
    from flatmpc.model_loader import load_model

    model = load_model(args.model)
    maps = derive_flatness(model.system, n_samples=args.samples, seed=args.seed, tol=args.tol)
    print(f"model {model.name} ({model.path})")
    from flatmpc.flatness.summary import render_summary

    sc = model.scenario  # a nonlinear state map is shown linearized at the scenario's initial state if it names one
    x0 = dict(sc.x0) if sc is not None else {}
    named = bool(x0) and set(x0) == set(model.system.state_names)
    print(render_summary(maps, model.system.state_vector(x0) if named else None, "the scenario's initial state"))
    if not maps.verification.passed:
        if args.strict:
            return 1
        import sys

        print("warning: the verification FAILED (see above); exit code 0 because --strict was not given "
              "(--strict exits 1, e.g. in CI)", file=sys.stderr)
    return 0
