"""Building a controller with the options a user gave: a refused value is a usage error, a refused
configuration is the controller's.

Call contract
-------------
::

    ctrl = build_controller(exp, "mpc-df", {"Np": 30, "solver": "daqp"}, given=("Np",))

``exp.make_controller(name, **overrides)`` builds it. When that raises a
:class:`~flatmpc.errors.ConfigurationError` and some of the ``given`` options (those the user
typed: ``--set``, ``--solver``, ``--setpoint``) were among the overrides, the controller is built
once more without them: when that build passes, the given options caused the refusal, and
:class:`OptionValueError` (a usage error: exit code 2) says so with the controller's message;
when it fails too, the configuration itself (the model, its scenario, its limits) is refused and
the first error is raised unchanged (a run failure: exit code 1, or a "refused" column in
``flatmpc compare``). Only the failing path builds twice.

``check_run_fits(exp, controller)`` refuses a run whose logs would not fit in memory
(:func:`flatmpc.simulation.memory.check_memory` on the experiment's steps) with
:class:`RunTooLargeError`, a usage error like ``flatmpc plan --points`` and a sweep too large: the
duration and sample time asked for are refused before any work.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from flatmpc.errors import ConfigurationError, UnknownOptionError, reraise_interrupt

__all__ = ["OptionValueError", "RunTooLargeError", "build_controller", "check_run_fits"]


class OptionValueError(ConfigurationError):
    """An option value the user gave a controller is refused by it (a usage error: exit code 2).

    Attributes
    ----------
    controller : str
        The controller's registry name.
    options : tuple of str
        The options the user gave it.
    """

    usage_error = True

    def __init__(self, message: str, controller: str = "", options: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.controller, self.options = controller, tuple(options)


class RunTooLargeError(ConfigurationError):
    """A closed-loop run whose logs would not fit in memory, refused before any work (a usage error: exit 2)."""

    usage_error = True


def check_run_fits(exp: Any, controller: Any) -> int:
    """The estimated memory [bytes] of ``exp.run(controller)``'s logs; RunTooLargeError when it does not fit.

    The estimate is :func:`flatmpc.simulation.memory.check_memory`'s for the experiment's steps
    (its duration over its sample time) and the plant options the controller runs with.
    """
    from flatmpc.simulation.grid import _steps
    from flatmpc.simulation.memory import check_memory

    sc = exp.scenario
    try:
        return check_memory(_steps(sc.duration, sc.Ts), exp.system, controller, exp.options_for(controller))
    except UnknownOptionError:
        raise
    except ConfigurationError as exc:
        raise RunTooLargeError(" ".join(str(exc).split())) from None


def build_controller(exp: Any, name: str, overrides: Mapping[str, Any], given: Iterable[str] = ()) -> Any:
    """``exp.make_controller(name, **overrides)``, a refusal caused by the ``given`` options a usage error.

    Parameters
    ----------
    exp : Experiment
        Builds the controller (:meth:`flatmpc.experiment.Experiment.make_controller`).
    name : str
        Registry name.
    overrides : mapping of str to value
        Every factory keyword (the user's and the command's own defaults).
    given : iterable of str
        The keys of ``overrides`` the user gave.

    Raises
    ------
    OptionValueError
        The controller refuses the given options (it builds without them).
    ConfigurationError
        The controller refuses the configuration without them too (unchanged).
    UnknownOptionError
        An unknown option name (unchanged: a usage error already).
    """
    overrides = dict(overrides)
    try:
        return exp.make_controller(name, **overrides)
    except UnknownOptionError:
        raise
    except ConfigurationError as exc:
        mine = tuple(k for k in dict.fromkeys(given) if k in overrides)
        if getattr(exc, "usage_error", False) or not mine:
            raise
        try:
            exp.make_controller(name, **{k: v for k, v in overrides.items() if k not in mine})
        except Exception as again:  # refused without them too: the configuration's, not the options'
            reraise_interrupt(again)
            raise exc from None
        text = " ".join(str(exc).split())
        shown = ", ".join(f"{k}={overrides[k]!r}" for k in mine)
        raise OptionValueError(
            f"{name} refuses the option(s) given ({shown}): {text} Without them it builds; change or drop them.",
            controller=name, options=mine) from None
