"""The ``flatmpc`` command line: one module per subcommand.

Each subcommand module defines ``HELP`` (one line), ``configure(parser)`` (adds its arguments;
no heavy imports at module level) and ``run(args) -> int`` (the exit code). Exit codes, the same
in every command:

* 0 success;
* 1 a run that failed: a diverging simulation, a solver failure, a controller that refuses the
  model's configuration (``compare`` runs the others and exits 1 at the end), an error in the
  user's model file, an output that cannot be written (a folder that is a file, no permission);
* 2 a usage error, refused before any work: an unknown command, option, model, controller, road,
  solver or name (the message lists the valid ones), a value of the wrong type or range, flags
  that do not go together (:class:`flatmpc.cli._args.UsageError`), an option value a controller
  refuses (``--set``, a bench case's ``@KEY=VALUE``: :class:`flatmpc.compare.build.OptionValueError`),
  a run too large for the memory or the setup-time cap (``--duration``, ``--points``, a sweep's
  size, a controller's Np: :class:`flatmpc.compare.build.RunTooLargeError`);
* 130 interrupted (Ctrl-C).

Every error is one line on stderr, ``flatmpc <command>: error: <what>``, without a traceback;
``--debug`` (before or after the subcommand, or ``FLATMPC_DEBUG=1``) re-raises it so that
Python prints the traceback. An error that is not a flatmpc error is reported as an internal
error with its type and message. A closed stdout (``flatmpc simulate | head``) ends the
command quietly with exit code 1 (Python's recommended handling of a broken pipe).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from flatmpc.errors import FlatMPCError, UnknownOptionError, is_interrupt

__all__ = ["main"]

SUBCOMMANDS = ("derive", "analyze", "simulate", "reproduce", "compare", "bench", "export", "sweep", "plan")


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line, ``flatmpc <command>: error: <what>`` (exit 2).

    ``--help`` still prints the full usage; subcommand parsers are of this class too.
    """

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (--help for the usage)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    from flatmpc import __version__

    parser = _Parser(
        prog="flatmpc", description="Flatness-based model predictive control: derive, simulate, compare, benchmark."
    )
    parser.add_argument("--version", action="version", version=f"flatmpc {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            mod = importlib.import_module(f"flatmpc.cli.{name}")
        except ModuleNotFoundError as exc:  # a subcommand module not installed in this build
            if exc.name != f"flatmpc.cli.{name}":
                raise
            continue
        # argparse %-formats a subcommand's help (not its description): a literal "%" is written "%%" there
        p = sub.add_parser(name, help=mod.HELP.replace("%", "%%"), description=mod.HELP)
        mod.configure(p)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the Python traceback of an error")
        p.set_defaults(_run=mod.run, _parser=p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``flatmpc`` command; returns the exit code (module docstring)."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # named by the subcommand's parser: "flatmpc plan: error: unrecognized arguments: ..." (exit 2)
        getattr(args, "_parser", parser).error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    debug = bool(getattr(args, "debug", False)) or os.environ.get("FLATMPC_DEBUG", "").strip() not in ("", "0")
    where = f"flatmpc {args.command}"
    _line_buffered()  # stdout and stderr interleave line by line in one pipe (2>&1), as on a terminal
    try:
        code = int(args._run(args))
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        _silence_stdout()
        return 1
    except BaseException as exc:
        if debug or isinstance(exc, SystemExit):
            raise
        return _report(where, exc)


def _line_buffered() -> None:
    """Make stdout line-buffered where it is a pipe or a file: a warning on stderr then lands between whole
    lines of the output, not inside one."""
    reconfigure = getattr(sys.stdout, "reconfigure", None)
    if reconfigure is not None:
        try:
            reconfigure(line_buffering=True)
        except (ValueError, OSError):  # a stream that cannot be reconfigured: keep its buffering
            pass


def _report(where: str, exc: BaseException) -> int:
    """Print the one-line message for ``exc`` and return its exit code."""
    if is_interrupt(exc):
        _say(f"{where}: interrupted; no partial result file was left (files are written whole or not at all).")
        return 130
    if isinstance(exc, UnknownOptionError) or getattr(exc, "usage_error", False) is True:
        _say(f"{where}: error: {' '.join(str(exc).split())}")
        return 2
    text = " ".join(str(exc).split()) or "(no message)"
    if text.startswith(f"{where}: "):  # a message that names the command already: said once
        text = text[len(where) + 2:]
    if isinstance(exc, FlatMPCError):
        _say(f"{where}: error: {type(exc).__name__}: {text}")
    elif isinstance(exc, MemoryError):
        _say(f"{where}: error: out of memory; run a shorter duration or a larger sample time (--debug for "
             "the traceback).")
    elif isinstance(exc, OSError):
        _say(f"{where}: error: {type(exc).__name__}: {text} (--debug for the traceback).")
    else:
        _say(f"{where}: internal error: {type(exc).__name__}: {text}. Rerun with --debug for the traceback "
             "and report it.")
    return 1


def _say(line: str) -> None:
    try:
        sys.stdout.flush()
    except (BrokenPipeError, ValueError):
        _silence_stdout()
    print(line, file=sys.stderr)


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass
