"""``flatmpc analyze MODEL``: is the model flat, and through which output.

MODEL is a bundled name (``quarter_car``) or the path of a model file. Prints
:meth:`FlatnessAnalysis.summary` (controllability rank, static-feedback linearizability, the
Brunovsky flat output of the system or its linearization, the candidate output's relative
degrees, decoupling matrix and dynamic extension) or, with ``--json``, the analysis as JSON.

Examples::

    flatmpc analyze quarter_car
    flatmpc analyze quarter_car --output zu
    flatmpc analyze models/my_model.py --box th=-0.3:0.3 --samples 256 --json analysis.json

Exit codes: 0 the analysis ran (whatever its verdict; with ``--strict``: and a flat output was
found), 1 ``--strict`` without a flat output, or the model failed to load, 2 bad input (unknown
model, a name in ``--box`` or ``--output`` that the model does not have, an output that does
not parse).
"""

from __future__ import annotations

import argparse
import json
import math

from flatmpc.cli._args import positive_float, positive_int

__all__ = ["HELP", "configure", "run"]

HELP = "tell whether a model is flat and through which output (linearizability, Brunovsky output, extension)"


def box_entry(text: str) -> tuple[str, tuple[float, float]]:
    """``NAME=LOW:HIGH`` with finite numbers, LOW < HIGH (e.g. ``th=-0.3:0.3``)."""
    name, sep, rest = text.partition("=")
    lo_s, colon, hi_s = rest.partition(":")
    try:
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        lo = hi = math.nan
    if not sep or not colon or not name.strip() or not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise argparse.ArgumentTypeError(
            f"expected NAME=LOW:HIGH with finite numbers and LOW < HIGH, e.g. th=-0.3:0.3, received {text!r}"
        )
    return name.strip(), (lo, hi)


class _BoxAction(argparse.Action):
    """Collects repeated ``--box NAME=LOW:HIGH``; a name given twice is a usage error."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        current = dict(getattr(namespace, self.dest, None) or {})
        name, pair = values  # type: ignore[misc]
        if name in current:
            parser.error(f"{option_string} {name}=... given twice; give each signal once")
        current[name] = pair
        setattr(namespace, self.dest, current)


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``analyze`` arguments to ``parser``."""
    parser.add_argument("model", metavar="MODEL", help="bundled model name (e.g. quarter_car) or path to a model .py")
    parser.add_argument(
        "--output", action="append", default=None, metavar="EXPR",
        help="analyse this candidate flat output instead of the model's, in state, disturbance and parameter names "
             "(e.g. 'ms*zs + mu*zu'); once per input, in input order",
    )
    parser.add_argument(
        "--box", type=box_entry, action=_BoxAction, default=None, metavar="NAME=LOW:HIGH",
        help="override a state's, input's or disturbance's sampling range (Signal.range); repeatable",
    )
    parser.add_argument("--samples", type=positive_int, default=64, metavar="N",
                        help="Sobol samples of the box (rounded up to a power of two; default 64)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the Sobol scrambling (default 0)")
    parser.add_argument("--rtol", type=positive_float, default=1e-9,
                        help="relative rank tolerance (default 1e-9, times the matrix size)")
    parser.add_argument("--normalize", choices=("max", "first"), default="max",
                        help="scale the linear flat output so that its largest coefficient is 1 (max, default) or "
                             "its first nonzero one (first)")
    parser.add_argument("--no-derive", action="store_true",
                        help="skip the derive_flatness check of each output found (faster)")
    parser.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                        help="write the analysis as JSON to FILE (no FILE: to stdout instead of the summary)")
    parser.add_argument("--strict", action="store_true", help="exit 1 when no flat output is found")


def run(args: argparse.Namespace) -> int:
    """Load the model, analyse it, print the summary (or JSON); returns the exit code."""
    from flatmpc.errors import ConfigurationError, DimensionError
    from flatmpc.flatness.analysis import analyze
    from flatmpc.model_loader import load_model

    if args.json not in (None, "-"):
        from flatmpc.simulation.files import check_output_file

        check_output_file(args.json, "--json file")
    model = load_model(args.model)
    system = model.system
    if args.output is not None and len(args.output) != system.nu:
        raise _usage(DimensionError(
            f"--output: {model.name} has {system.nu} input(s) ({', '.join(system.input_names)}), so give "
            f"--output once per input; received {len(args.output)}."
        ))
    try:
        result = analyze(system, output=args.output, box=args.box, n_samples=args.samples, seed=args.seed,
                         rtol=args.rtol, normalization=args.normalize, derive_check=not args.no_derive)
    except ConfigurationError as exc:  # an output that does not parse, a bad box pair: the user's input
        raise _usage(exc) from None
    from flatmpc.simulation.files import finite_json

    found = result.suggested_output is not None
    doc = json.dumps(finite_json(result.to_dict()), indent=2, allow_nan=False)
    if args.json == "-":
        print(doc)
    else:
        print(f"model {model.name} ({model.path})")
        print(result.summary())
        if args.json is not None:
            from flatmpc.simulation.files import atomic_write_text

            print(f"wrote {atomic_write_text(args.json, doc + chr(10))}")
    return 1 if args.strict and not found else 0


def _usage(exc: Exception) -> Exception:
    exc.usage_error = True  # type: ignore[attr-defined]  (the dispatcher exits 2)
    return exc
