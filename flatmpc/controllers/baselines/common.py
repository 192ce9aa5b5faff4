"""What the static-feedback baselines share: options from layered mappings, input limits, the protocol base.

Call contract
-------------
* ``options_from(cls, controller, *layers) -> cls(**merged)``: the options dataclass from mappings
  of its fields, later layers winning; a key that is not a field raises
  :class:`~flatmpc.errors.UnknownOptionError`.
* ``u_limits`` (:data:`ULimits`): None, one ``(u_min, u_max)`` pair for every input, or one pair
  per input in the system's input order [unit(u)]; ``_check_limits`` normalizes it in an options
  constructor, ``_limit_arrays`` gives the (lo, hi) arrays of shape (nu,) a controller clips with,
  ``_scenario_u_limits`` reads it from a scenario's resolved input limits.
* ``_Base``: the protocol attributes of a baseline (``n_preview = 0``, ``n_dbar_orders = 1``,
  ``last_v = None``, ``flat_input_hold = False``), ``reset``, ``describe`` and ``_clip``, which
  saturates the controller's u buffer in place and logs each saturation as a ``"saturated"`` event
  (status SATURATED).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.scenario import Scenario
from flatmpc.system import FlatSystem


def options_from(cls: type, controller: str, *layers: Mapping[str, Any]) -> Any:
    """Build the options dataclass ``cls`` from mappings of fields (later ones win).

    Raises
    ------
    UnknownOptionError
        A key is not a field of ``cls`` (the message lists the valid ones).
    """
    valid = [f.name for f in dataclasses.fields(cls)]
    merged: dict[str, Any] = {}
    for layer in layers:
        for k, v in layer.items():
            if k not in valid:
                raise UnknownOptionError(f"option of controller {controller!r}", k, valid)
            merged[k] = v
    return cls(**merged)


def _is_real(v: Any) -> bool:
    """A real number (not a bool, not a string)."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


ULimits = tuple[float, float] | tuple[tuple[float, float], ...]
"""``(u_min, u_max)`` for every input, or one ``(u_min, u_max)`` pair per input [unit(u)]."""


def _check_limits(u_limits: Any, where: str) -> ULimits | None:
    """Normalize ``u_limits``: None, one (lo, hi) pair of floats, or a tuple of per-input pairs."""
    if u_limits is None:
        return None
    try:
        arr = np.asarray(u_limits, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros((0, 0))
    if not (arr.shape == (2,) or (arr.ndim == 2 and arr.shape[1] == 2 and arr.shape[0] >= 1)):
        raise ConfigurationError(
            f"{where}.u_limits: expected (u_min, u_max), one (u_min, u_max) pair per input, or None, received "
            f"{u_limits!r}."
        )
    pairs = arr.reshape(-1, 2)
    if np.any(np.isnan(pairs)) or np.any(pairs[:, 0] >= pairs[:, 1]):
        raise ConfigurationError(f"{where}.u_limits: need u_min < u_max (no NaN), received {u_limits!r}.")
    if arr.ndim == 1:
        return (float(arr[0]), float(arr[1]))
    return tuple((float(a), float(b)) for a, b in pairs)


def _limit_arrays(lim: ULimits | None, nu: int, where: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo, hi) arrays of shape (nu,) from normalized ``u_limits`` (None: no clipping)."""
    if lim is None:
        return None
    arr = np.asarray(lim, dtype=float).reshape(-1, 2)
    if arr.shape[0] == 1:
        arr = np.tile(arr, (nu, 1))
    if arr.shape[0] != nu:
        raise DimensionError(
            f"{where}.u_limits: expected one (u_min, u_max) pair or {nu} pairs (one per input), received "
            f"{arr.shape[0]} pairs. Give one pair per input, in the system's input order."
        )
    return arr[:, 0].copy(), arr[:, 1].copy()


def _scenario_u_limits(system: FlatSystem, scenario: Scenario, name: str) -> dict[str, Any]:
    """``{"u_limits": ...}`` from the scenario's input limits: one pair, or one per input (empty without any)."""
    limits = scenario.resolve_limits(system)
    if not limits.has_input_limits:
        return {}
    lo, hi = limits.u_lo, limits.u_hi
    if np.all(lo == lo[0]) and np.all(hi == hi[0]):
        return {"u_limits": (float(lo[0]), float(hi[0]))}
    return {"u_limits": tuple((float(a), float(b)) for a, b in zip(lo, hi, strict=True))}


class _Base:
    """Common protocol attributes of the static-feedback baselines."""

    name: str = ""


    flat_input_hold: bool = False  # computes u itself: the plant holds u (zero-order hold)
    def __init__(self, system: FlatSystem) -> None:
        self.system = system
        self.n_preview = 0
        self.n_dbar_orders = 1
        self.last_v: np.ndarray | None = None
        self.last_status = StepStatus.OK
        self.events: list[ControllerEvent] = []
        self._u = np.zeros(system.nu)

    def reset(self) -> None:
        """Forget the events and the last status (the baselines have no other internal state)."""
        self.events = []
        self.last_status = StepStatus.OK
        self._u[:] = 0.0
        self._k = 0

    def _clip(self, lim: ULimits | None, t: float = float("nan")) -> None:
        """Saturate u at ``lim`` (per input); each saturation is a ``"saturated"`` event (status SATURATED)."""
        k = getattr(self, "_k", 0)
        self._k = k + 1
        if lim is None:
            self.last_status = StepStatus.OK
            return
        if getattr(self, "_lim_src", None) is not lim:  # arrays once per options object
            self._lim_src = lim
            self._lim = _limit_arrays(lim, self.system.nu, type(self).__name__)
        lo, hi = self._lim
        u = self._u
        if np.any(u < lo) or np.any(u > hi):
            before = u.tolist()
            np.clip(u, lo, hi, out=u)
            self.last_status = StepStatus.SATURATED
            self.events.append(ControllerEvent(k, float(t), "saturated", f"u = {before} saturated to {u.tolist()}"))
        else:
            self.last_status = StepStatus.OK

    def describe(self) -> str:
        """One line: the law, and that a reference is ignored (passive, skyhook)."""
        ref = getattr(self.options, "reference", None)
        note = "" if ref is None else f"; ignores the reference {ref!r} (not a tracking controller)"
        return f"{self.name}: {type(self).__name__} on {self.system.name}{note}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.system.name!r})"
