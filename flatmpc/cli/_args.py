"""Argument types shared by the subcommands (argparse ``type=`` callables).

Each raises :class:`argparse.ArgumentTypeError` with what was expected and what was received;
argparse turns that into a usage error (exit code 2).
"""

from __future__ import annotations

import argparse
import ast
import math
import re

from flatmpc.errors import ConfigurationError

__all__ = [
    "NamedValuesAction",
    "SetpointAction",
    "UsageError",
    "add_estimator_arguments",
    "add_plant_arguments",
    "add_scenario_arguments",
    "add_setpoint_arguments",
    "add_x0_argument",
    "assignment",
    "controller_assignment",
    "engine_note",
    "engine_words",
    "int_list",
    "limit_spec",
    "name_value",
    "nonnegative_int",
    "plant_note",
    "positive_float",
    "positive_int",
    "sensor_spec",
    "setpoint_reference",
    "setpoint_spec",
    "state_value_spec",
]


class UsageError(ConfigurationError):
    """A command line that cannot run as given: flags that do not go together, a value refused before any work
    (a usage error: the dispatcher exits 2 with the message)."""

    usage_error = True


def positive_int(text: str) -> int:
    """An integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, received {text!r}")
    return value


def nonnegative_int(text: str) -> int:
    """An integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, received {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (durations, sample times, tolerances)."""
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, received {text!r}")
    return value


def int_list(text: str) -> tuple[int, ...]:
    """Comma-separated integers >= 1, e.g. ``5,10,20``."""
    try:
        values = tuple(int(p) for p in text.split(",") if p.strip())
    except ValueError:
        values = ()
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers >= 1, received {text!r}")
    return values


def name_value(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` with a finite number, e.g. ``h2=10`` (a setpoint or a state of a plan)."""
    name, sep, val = text.partition("=")
    try:
        value = float(val)
    except ValueError:
        value = math.nan
    if not sep or not name.strip() or not math.isfinite(value):
        several = "," in text and text.count("=") > 1
        raise argparse.ArgumentTypeError(
            f"expected NAME=VALUE with a finite number, e.g. h2=10, received {text!r}"
            + ("; repeat the option, one NAME=VALUE each (e.g. --from y1=0 --from y2=1)" if several else ""))
    return name.strip(), value


def setpoint_spec(text: str) -> tuple[str, float | tuple[tuple[float, float], ...]]:
    """``NAME=VALUE`` or ``NAME=VALUE@TIME,VALUE@TIME,...`` (steps, times [s] strictly increasing).

    Validated as :class:`flatmpc.references.Setpoint` validates (finite values, increasing times).
    """
    from flatmpc.errors import FlatMPCError
    from flatmpc.references import Setpoint

    name, sep, rest = text.partition("=")
    name = name.strip()
    if not sep or not name or not rest.strip():
        raise argparse.ArgumentTypeError(
            f"expected OUTPUT=VALUE or OUTPUT=VALUE@TIME,VALUE@TIME (e.g. h2=10@0,15@20), received {text!r}"
        )
    value: float | tuple[tuple[float, float], ...]
    try:
        if "@" in rest:
            steps = []
            for part in rest.split(","):
                v, at, t = part.partition("@")
                if not at:
                    raise ValueError(part)
                steps.append((float(t), float(v)))
            value = tuple(steps)
        else:
            value = float(rest)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--setpoint {text!r}: every entry must be VALUE@TIME with numbers (e.g. h2=10@0,15@20)"
        ) from None
    try:
        Setpoint({name: value})
    except FlatMPCError as exc:
        raise argparse.ArgumentTypeError(f"--setpoint {text!r}: {exc}") from None
    return name, value


class SetpointAction(argparse.Action):
    """Collects repeated ``--setpoint OUTPUT=...`` into a dict; an output given twice is a usage error."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        current = dict(getattr(namespace, self.dest, None) or {})
        name, value = values  # type: ignore[misc]
        if name in current:
            parser.error(f"{option_string} {name}=... given twice; give each output once (steps as VALUE@TIME,...)")
        current[name] = value
        setattr(namespace, self.dest, current)


def limit_spec(text: str) -> tuple[str, tuple[float, float]]:
    """``NAME=LO:HI`` (e.g. ``FA=-1500:1500``, ``u=0:30``; an empty side is unbounded: ``u=:30``)."""
    name, sep, rng = text.partition("=")
    lo_s, sep2, hi_s = rng.partition(":")
    name = name.strip()
    try:
        lo = float(lo_s) if lo_s.strip() else -math.inf
        hi = float(hi_s) if hi_s.strip() else math.inf
        ok = bool(sep and sep2 and name)
    except ValueError:
        ok = False
    if not ok:
        raise argparse.ArgumentTypeError(f"expected NAME=LOW:HIGH (e.g. FA=-1500:1500 or u=:30), received {text!r}")
    if math.isnan(lo) or math.isnan(hi) or not lo < hi:
        raise argparse.ArgumentTypeError(f"--limit {text!r}: need LOW < HIGH (numbers, no NaN), received {lo}:{hi}")
    return name, (lo, hi)


class NamedValuesAction(argparse.Action):
    """Collect a repeatable ``--OPTION NAME=...`` (its ``type`` gives ``(name, value)``) into a dict; a name
    given twice is a usage error naming the option."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        name, value = values  # type: ignore[misc]
        current = dict(getattr(namespace, self.dest, None) or {})
        if name in current:
            parser.error(f"{option_string} {name}: given twice; give each name once")
        current[name] = value
        setattr(namespace, self.dest, current)


def add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    """``--scenario NAME`` and repeatable ``--limit NAME=LO:HI`` (limits on inputs, states, quantities)."""
    parser.add_argument("--scenario", default=None, metavar="NAME",
                        help="a named scenario of the model file (its scenarios()); default: the command's")
    parser.add_argument("--limit", dest="limits", type=limit_spec, action=NamedValuesAction, default=None,
                        metavar="NAME=LO:HI",
                        help="limit an input (hard), a state or a quantity (soft), e.g. FA=-1500:1500; repeatable")


def state_value_spec(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` of ``--x0`` (a finite number)."""
    name, sep, val = text.partition("=")
    try:
        value = float(val)
        ok = bool(sep and name.strip()) and math.isfinite(value)
    except ValueError:
        ok = False
    if not ok:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with a finite number (e.g. theta=1.5712), received "
                                         f"{text!r}")
    return name.strip(), value


def add_x0_argument(parser: argparse.ArgumentParser) -> None:
    """Repeatable ``--x0 NAME=VALUE``: the initial state's overrides."""
    parser.add_argument("--x0", dest="x0", type=state_value_spec, action=NamedValuesAction, default=None,
                        metavar="NAME=VALUE",
                        help="start with this state at VALUE (its unit), the others at the scenario's x0; repeatable")


def add_plant_arguments(parser: argparse.ArgumentParser) -> None:
    """Repeatable ``--plant-param NAME=VALUE``: the simulated plant's value of a model parameter."""
    parser.add_argument("--plant-param", dest="plant_parameters", type=name_value, action=NamedValuesAction,
                        default=None, metavar="NAME=VALUE",
                        help="the plant's value of a model parameter [its unit], the controllers keep the model's "
                        "(plant != model), e.g. ms=260; repeatable (default: the scenario's plant)")


def plant_note(system: object, plant_parameters: dict[str, float] | None) -> str | None:
    """One line naming every ``--plant-param`` beside the model's value, or None without any."""
    from flatmpc.uncertainty import plant_parameters_text

    return plant_parameters_text(system, plant_parameters)  # type: ignore[arg-type]


_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_:.\-]*")


def assignment(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` (``--set``) with VALUE a Python literal, inf/-inf, true/false in any case (a bool), or a bare
    word taken as a string (``--set prediction_hold=v``, ``--set solver=daqp``: the shell strips quotes)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (e.g. v_max=0.001), received {text!r}")
    v = value.strip()
    if v.lower() in ("inf", "+inf", "-inf"):
        return key.strip(), math.copysign(math.inf, -1.0 if v.startswith("-") else 1.0)
    if v.lower() in ("true", "false"):  # a shell user writes --set chain_every_step=true
        return key.strip(), v.lower() == "true"
    try:
        return key.strip(), ast.literal_eval(v)
    except (ValueError, SyntaxError):
        if _WORD.fullmatch(v):
            return key.strip(), v
        raise argparse.ArgumentTypeError(
            f"the value of {key.strip()!r} must be a number, a tuple, a word or a quoted string, received {v!r} "
            "(e.g. --set v_max=0.001, --set 'u_min=(-1.0,)', --set prediction_hold=v)"
        ) from None


def controller_assignment(text: str) -> tuple[str, str, object]:
    """``CONTROLLER.KEY=VALUE`` (``compare --set``): one option of one compared controller, VALUE as
    :func:`assignment` reads it, e.g. ``mpc-df.prediction_hold=v``."""
    key, value = assignment(text)
    name, dot, option = key.rpartition(".")
    if not dot or not name or not option:
        raise argparse.ArgumentTypeError(
            f"expected CONTROLLER.KEY=VALUE (e.g. mpc-df.Np=30, mpc-df.prediction_hold=v), received {text!r}")
    return name, option, value


def engine_words(metadata: dict[str, object]) -> str:
    """``", step in C"`` / ``", step in Python"`` for a controller that says where its step runs (MPC-DF's
    ``controller_engine`` in a result's metadata), else ``""``."""
    engine = metadata.get("controller_engine")
    return {"c": ", step in C", "python": ", step in Python"}.get(engine, "") if isinstance(engine, str) else ""


def engine_note(name: str, metadata: dict[str, object]) -> str | None:
    """The note for a controller whose ``engine="auto"`` could not take the C step (its ``engine_reason`` in the
    result's metadata), or None (the step in C, or Python chosen with ``engine="python"``)."""
    why = metadata.get("controller_engine_reason")
    if metadata.get("controller_engine") != "python" or not why:
        return None
    hint = ""
    if name == "mpc-df" and "disturbance_model='preview'" in str(why):
        hint = (" On the command line: --controller mpc-df-preview (MPC-DF with disturbance_model='preview'), or "
                "--set disturbance_model=preview.")
    return (f"{name} runs its step in Python, not in C: {why}. The closed loop is the same to rounding, only "
            "slower; engine='python' chooses it without this note, engine='c' raises with this reason." + hint)


def sensor_spec(text: str) -> dict[str, float | None]:
    """``NAME[=DENSITY],...`` (``--sensors``): a choice among the model's sensors, optional densities."""
    from flatmpc.errors import FlatMPCError
    from flatmpc.sensors import parse_sensor_spec

    try:
        return parse_sensor_spec(text)
    except FlatMPCError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_estimator_arguments(parser: argparse.ArgumentParser) -> None:
    """``--estimator {ekf,ukf}``, ``--sensors NAME[=DENSITY],...`` and ``--sensor-rate HZ`` (simulate, compare)."""
    parser.add_argument("--estimator", choices=("ekf", "ukf"), default=None,
                        help="estimate the state and the road from the model's sensors (flatmpc.estimation): the "
                        "controller reads the estimate, not the plant (default: the scenario's, else none)")
    parser.add_argument("--sensors", type=sensor_spec, default=None, metavar="NAME[=DENSITY],...",
                        help="which of the model's sensors the estimator reads, optionally with another noise "
                        "density [unit/sqrt(Hz)], e.g. suspension_deflection,chassis_acceleration=2e-3")
    parser.add_argument("--sensor-rate", type=positive_float, default=None, metavar="HZ",
                        help="the sensors' sample rate [Hz], the control rate divided by a whole number "
                        "(default: the control rate)")


def add_setpoint_arguments(parser: argparse.ArgumentParser) -> None:
    """Repeatable ``--setpoint OUTPUT=VALUE[@T,...]`` and ``--transition SECONDS`` (simulate, compare)."""
    parser.add_argument(
        "--setpoint", type=setpoint_spec, action=SetpointAction, default=None, metavar="OUTPUT=VALUE[@T,...]",
        help="track a setpoint of a flat output instead of the scenario's reference, e.g. y=0.01 or steps "
        "h2=10@0,15@20 (value@time [s]); repeat for each output (one not named keeps the scenario setpoint's)",
    )
    parser.add_argument(
        "--transition", type=positive_float, default=None, metavar="SECONDS",
        help="with --setpoint steps: plan each step as a rest-to-rest motion of this duration [s]",
    )


def setpoint_reference(args: argparse.Namespace, maps: object = None, base: object = None) -> object | None:
    """The Setpoint of ``--setpoint``/``--transition`` (None without), checked against ``maps`` if given; the flat
    outputs it does not name keep the steps of ``base`` (the scenario's reference) when that is a Setpoint.

    Raises UnknownOptionError for an unknown or missing output and UsageError for
    ``--transition`` without ``--setpoint`` (both exit 2).
    """
    if args.setpoint is None:
        if args.transition is not None:
            raise UsageError("--transition applies to --setpoint steps; give --setpoint OUTPUT=V@T,... too.")
        return None
    from flatmpc.references import Setpoint

    values = dict(args.setpoint)
    if isinstance(base, Setpoint):  # --setpoint surge=2 on a scenario that also sets sway: sway keeps its steps
        for name, steps in base.steps.items():
            values.setdefault(name, [tuple(st) for st in steps])
    reference = Setpoint(values, transition=args.transition)
    if maps is not None:
        reference.bind(maps)  # type: ignore[arg-type]
    return reference
