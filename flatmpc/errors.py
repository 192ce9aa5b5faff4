"""The one exception hierarchy of flatmpc.

Every error a user can trigger is a subclass of :class:`FlatMPCError`, and also of the
built-in exception that fits it, so ``except ValueError`` keeps working. Messages say what
was expected, what was received, and end with what to do.

Ctrl-C: a library may wrap a KeyboardInterrupt (CasADi re-raises one from inside its calls as a
RuntimeError with its text; a caller may turn that into a FlatMPCError whose cause it is).
Every handler broad enough to catch such a wrapper calls :func:`reraise_interrupt` first, so
an interrupt is never taken for a failed solve, build or run.
"""

from __future__ import annotations

__all__ = [
    "ConfigurationError",
    "DimensionError",
    "DivergenceError",
    "FileError",
    "FlatMPCError",
    "FlatnessDomainError",
    "MissingFileError",
    "ModelNotFoundError",
    "NameClashError",
    "NotFlatError",
    "SingularityError",
    "SolverError",
    "SolverUnavailableError",
    "UnknownOptionError",
    "is_interrupt",
    "reraise_interrupt",
]


def is_interrupt(exc: BaseException) -> bool:
    """True for a KeyboardInterrupt, also one a library wrapped (it, its text, or its cause or context chain)."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt) or "KeyboardInterrupt" in str(e):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def reraise_interrupt(exc: BaseException) -> None:
    """Raise KeyboardInterrupt (chained to ``exc``) when ``exc`` is or wraps one; return otherwise."""
    if isinstance(exc, KeyboardInterrupt):
        raise exc
    if is_interrupt(exc):
        raise KeyboardInterrupt(f"interrupted (wrapped in {type(exc).__name__})") from exc


class FlatMPCError(Exception):
    """Root of every error raised by flatmpc."""


class DimensionError(FlatMPCError, ValueError):
    """An array or expression has the wrong shape."""


class NameClashError(FlatMPCError, ValueError):
    """Two symbols, quantities or options share one name."""


class ConfigurationError(FlatMPCError, ValueError):
    """An option value is out of its valid range or inconsistent with another."""


class UnknownOptionError(FlatMPCError, ValueError):
    """A name (option, controller, road, solver, model) is not one of the valid ones."""

    def __init__(self, kind: str, received: str, valid: list[str] | tuple[str, ...], hint: str = "") -> None:
        self.kind = kind
        self.received = received
        self.valid = tuple(valid)
        msg = f"unknown {kind} {received!r}; valid: {', '.join(self.valid) or '(none)'}."
        if hint:
            msg += f" {hint}"
        super().__init__(msg)


class ModelNotFoundError(UnknownOptionError, FileNotFoundError):
    """A model was asked for by a name or path that does not exist."""


class NotFlatError(FlatMPCError, ValueError):
    """The system is not (static-feedback) flat through the given output.

    Attributes
    ----------
    relative_degrees : tuple of int
        Relative degree found for each output (``-1`` where the input never appeared).
    nx : int
        Number of states.
    """

    def __init__(self, message: str, relative_degrees: tuple[int, ...] = (), nx: int = 0) -> None:
        self.relative_degrees = tuple(relative_degrees)
        self.nx = nx
        super().__init__(message)


class FileError(FlatMPCError, OSError):
    """A file or folder flatmpc reads or writes is unusable (not a folder, read-only, full, damaged)."""


class MissingFileError(FileError, FileNotFoundError):
    """An input file (a road's samples, a saved result) does not exist."""


class SingularityError(FlatMPCError, ArithmeticError):
    """The decoupling matrix of the flatness input map is (near) singular at a point.

    Attributes
    ----------
    point : dict of str to float
        The point (states, inputs, disturbance derivatives by name) where it was detected.
    value : float
        The conditioning measure there: ``|det|`` relative to the largest value in the
        verification box (one input) or the smallest singular value relative to the largest.
    """

    def __init__(self, message: str, point: dict[str, float] | None = None, value: float = float("nan")) -> None:
        self.point = dict(point or {})
        self.value = float(value)
        super().__init__(message)


class FlatnessDomainError(FlatMPCError, ArithmeticError):
    """A flatness map cannot be evaluated at a point: its inverse has no (unique) solution there.

    Raised by the checked map evaluations of :class:`~flatmpc.flatness.FlatnessMaps` when the
    inverse state map or input map does not converge, leaves the branch verified in the box, or
    meets a singular decoupling matrix.

    Attributes
    ----------
    point : dict of str to float
        The point (flat coordinates or states, inputs, disturbance derivatives by name).
    residual : float
        The relative residual of the forward map at the returned solution (inf when none).
    map_name : str
        ``"from_flat"`` or ``"input_map"``.
    """

    def __init__(
        self, message: str, point: dict[str, float] | None = None, residual: float = float("inf"), map_name: str = ""
    ) -> None:
        self.point = dict(point or {})
        self.residual = float(residual)
        self.map_name = map_name
        super().__init__(message)


class SolverError(FlatMPCError, RuntimeError):
    """A numerical solver failed in a way the caller must handle."""


class SolverUnavailableError(UnknownOptionError, ImportError):
    """A solver backend was asked for that is known but not installed or not buildable here."""

    def __init__(self, kind: str, received: str, valid: list[str] | tuple[str, ...], hint: str = "") -> None:
        super().__init__(kind, received, valid, hint)
        msg = f"{kind} {received!r} is not available on this machine; available: {', '.join(self.valid) or '(none)'}."
        self.args = (f"{msg} {hint}" if hint else msg,)


class DivergenceError(FlatMPCError, RuntimeError):
    """A closed-loop simulation produced non-finite or exploding states.

    Attributes
    ----------
    step : int
        Index of the control step at which divergence was detected.
    controller : str
        Name of the controller in the loop.
    result : object
        The :class:`~flatmpc.simulation.SimulationResult` truncated to the steps before the
        divergence (the log is kept).
    """

    def __init__(self, message: str, step: int, controller: str, result: object = None) -> None:
        self.step = step
        self.controller = controller
        self.result = result
        super().__init__(message)
