"""End conditions of a plan: a point (setpoint, flat coordinates, or state and input) -> flat (z, v).

Call contract
-------------
::

    cond = end_conditions(maps, point, what, p, dbar, inputs=None, where="plan_point_to_point")   # -> Conditions
    x, u = check_in_box(maps, cond, what, box, p, dbar, where="plan_point_to_point")

A *point* is one of

* a setpoint ``{output: value}`` naming every flat output (at rest: derivatives and v zero);
  flat-output derivatives may be named too (``{"h2": 10, "h2_d1": 0.05, "h2_d2": 0}``: the names
  of ``maps.z_names`` and ``maps.v_names``), those not named are zero;
* a state ``{state: value}`` naming every state, optionally with every input
  (``{"x1": 1, "x2": 1, "u": 1}``), or an array of shape (nx,); the inputs may also be given
  apart (``inputs=``: a mapping naming every input or an array (nu,)).

z = ``to_flat(x)`` and, with inputs, v = ``flat_input(x, u)``; a state without inputs has v = 0.
:attr:`Conditions.at_rest` says whether the point is an equilibrium of the flat chain (every
derivative of every flat output, v included, zero): only such a point can be held.
:func:`check_in_box` refuses a point whose state or input leaves the verification box, and one where
the input map is 0/0 because the decoupling vanishes there (a singular point). A value beyond a bound
by no more than :data:`END_ROUNDING_TOL` of the bound's width (:func:`within_bound`) is on the bound:
a point at rest on a limit (a pump off, a heater at ambient) maps there up to rounding. ``where``
names the function the user called in every message.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError, reraise_interrupt
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.limits import limit_scale
from flatmpc.references.base import MissingNameError, output_offsets

__all__ = ["END_ROUNDING_TOL", "Conditions", "Point", "bound_scale", "box_of", "check_in_box", "check_not_singular",
           "end_conditions", "rest_tolerance", "within_bound"]

END_ROUNDING_TOL = 1e-9
"""Largest excess of an end point's state, input or quantity beyond a bound, as a fraction of the bound's
width (:func:`bound_scale`), still taken as on the bound. The maps' arithmetic rounds a point exactly on a
bound to a few 1e-16 relative (amplified by the maps' conditioning: 8e-16 V on a [0, 12] V pump command,
6e-14 K on a [293.15, 368] K heater outlet); anything a plan or a plant could feel, and the planning NLP's
feasibility tolerance (1e-6 of the width), is far above it, so an end point beyond a bound by more is
refused as outside it."""

Point = Mapping[str, float] | Sequence[float] | np.ndarray
"""A setpoint {output: value} (with derivatives optionally), a state {state: value} (with inputs
optionally) or a state array (nx,)."""


class PlanInputError(ConfigurationError):
    """A plan's end condition the maps cannot take (a usage error: exit code 2 in the CLI)."""

    usage_error = True


@dataclass(frozen=True)
class Conditions:
    """Flat boundary conditions of one end of a plan.

    Attributes
    ----------
    z : numpy.ndarray, shape (nz,)
        Flat coordinates (``maps.z_names``).
    v : numpy.ndarray, shape (nu,)
        v = y^(r) (``maps.v_names``).
    given : str
        How the point was given: ``"setpoint"``, ``"flat"`` (with derivatives), ``"state"``
        (v = 0) or ``"state+input"``.
    """

    z: np.ndarray
    v: np.ndarray
    given: str

    def moving(self, maps: FlatnessMaps) -> list[tuple[str, float]]:
        """The derivative coordinates (name, value) that are not zero (empty: at rest)."""
        tol = rest_tolerance(self.z, maps)
        deriv = [(n, float(val)) for k, (n, val) in enumerate(zip(maps.z_names, self.z, strict=True))
                 if k not in output_offsets(maps)]
        deriv += [(n, float(val)) for n, val in zip(maps.v_names, self.v, strict=True)]
        return [(n, val) for n, val in deriv if abs(val) > tol]

    def at_rest(self, maps: FlatnessMaps) -> bool:
        """True when every derivative and v is zero (to :func:`rest_tolerance`): an equilibrium."""
        return not self.moving(maps)


def rest_tolerance(z: np.ndarray, maps: FlatnessMaps) -> float:
    """Largest |derivative| still taken as zero: 1e-8 (1 + max |y_i|) [unit of y per s^j]."""
    ys = [abs(float(z[c])) for c in output_offsets(maps)]
    return 1e-8 * (1.0 + max(ys, default=0.0))


def bound_scale(lo: float, hi: float) -> float:
    """The width a bound's excess is measured against: hi - lo, or for a one-sided or empty interval the
    largest finite bound's magnitude (1 when there is none or it is 0) [unit of the signal]; the limits' own rule
    (:func:`flatmpc.limits.limit_scale`)."""
    return limit_scale(lo, hi)


def within_bound(val: float, lo: float, hi: float) -> bool:
    """True when ``val`` is finite and in [lo, hi] up to :data:`END_ROUNDING_TOL` of :func:`bound_scale`."""
    if not np.isfinite(val):
        return False
    tol = END_ROUNDING_TOL * bound_scale(lo, hi)
    return bool(lo - tol <= val <= hi + tol)


def box_of(maps: FlatnessMaps, box: Mapping[str, tuple[float, float]] | None) -> dict[str, tuple[float, float]]:
    """The verification box by state and input name: the signals' ranges, overridden by ``box``."""
    system = maps.system
    out = {s.name: (float(s.range[0]), float(s.range[1])) for s in (*system.states, *system.inputs)}
    for k, v in (box or {}).items():
        if k in out:
            out[k] = (float(v[0]), float(v[1]))
    return out


def _number(v: object) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(float(v))


def _inputs(maps: FlatnessMaps, inputs: object, what: str, where: str) -> np.ndarray:
    system = maps.system
    names = tuple(system.input_names)
    if isinstance(inputs, Mapping):
        for k, v in inputs.items():
            if k not in names:
                raise UnknownOptionError(f"input in {what}_input", str(k), names)
            if not _number(v):
                raise ConfigurationError(
                    f"{where}: {what}_input[{k!r}] must be a finite number, received {v!r}. Give a value in the "
                    "input's unit."
                )
        missing = [n for n in names if n not in inputs]
        if missing:
            raise MissingNameError("input", f"{what}_input", missing, names,
                                   hint="The inputs of an end point are all given or none.")
        return np.array([float(inputs[n]) for n in names])
    u = np.asarray(inputs, dtype=float).reshape(-1)
    if u.shape != (system.nu,):
        raise DimensionError(
            f"{where}: {what}_input must have shape ({system.nu},) ({', '.join(names)}), received {np.shape(inputs)}."
        )
    if not np.all(np.isfinite(u)):
        raise ConfigurationError(f"{where}: {what}_input must be finite, received {u.tolist()}.")
    return u


def end_conditions(maps: FlatnessMaps, point: Point, what: str, p: np.ndarray, dbar: np.ndarray,
                   inputs: Mapping[str, float] | Sequence[float] | np.ndarray | None = None,
                   where: str = "plan_point_to_point") -> Conditions:
    """Flat coordinates and v of one end point (module docstring), validated; messages start with ``where``.

    Raises
    ------
    UnknownOptionError
        A name is no flat output, derivative, state or input, or a required one is missing.
    ConfigurationError
        A value is not finite, or inputs are given with a setpoint.
    DimensionError
        A state or input array of the wrong length.
    SingularityError
        The state is a singular point of the maps (the inputs do not act there).
    """
    system = maps.system
    outputs, states, ins = tuple(system.output_names), tuple(system.state_names), tuple(system.input_names)
    flat_names = (*maps.z_names, *maps.v_names)
    u: np.ndarray | None = None
    if isinstance(point, Mapping):
        keys = [str(k) for k in point]
        for k in keys:
            if not _number(point[k]):
                raise ConfigurationError(
                    f"{where}: {what}[{k!r}] must be a finite number, received {point[k]!r}. Give a "
                    "value in the signal's unit."
                )
        if keys and all(k in flat_names for k in keys) and any(k in outputs for k in keys):
            missing = [n for n in outputs if n not in keys]
            if missing:
                raise MissingNameError("flat output", what, missing, outputs,
                                       hint=f"Give every flat output of {system.name!r}.")
            if inputs is not None:
                raise ConfigurationError(
                    f"{where}: {what}_input is given with a {what} of flat outputs; inputs go with a state. Give the "
                    f"flat outputs' derivatives instead ({', '.join(flat_names)}), or the {what} as a state."
                )
            z = np.array([float(point.get(n, 0.0)) for n in maps.z_names])
            v = np.array([float(point.get(n, 0.0)) for n in maps.v_names])
            return Conditions(z, v, "setpoint" if all(k in outputs for k in keys) else "flat")
        if keys and all(k in states or k in ins for k in keys) and any(k in states for k in keys):
            missing = [n for n in states if n not in keys]
            if missing:
                raise MissingNameError("state", what, missing, states,
                                       hint=f"A state point names every state of {system.name!r}.")
            x = system.state_vector({k: float(point[k]) for k in keys if k in states})
            given_u = {k: float(point[k]) for k in keys if k in ins}
            if given_u:
                if inputs is not None:
                    raise ConfigurationError(
                        f"{where}: the {what}'s inputs are given twice ({what} names {', '.join(given_u)} and "
                        f"{what}_input is given); give them once."
                    )
                u = _inputs(maps, given_u, what, where)
        else:
            bad = next((k for k in keys if k not in flat_names and k not in states and k not in ins),
                       keys[0] if keys else "")
            raise UnknownOptionError(
                f"flat output in {what}", bad, outputs,
                hint=f"A point names every flat output (a setpoint at rest, derivatives "
                f"{', '.join(n for n in flat_names if n not in outputs)} optional) or every state of "
                f"{system.name!r} ({', '.join(states)}; inputs {', '.join(ins)} optional), not a mix.",
            )
    else:
        x = np.asarray(point, dtype=float).reshape(-1)
        if x.shape != (system.nx,):
            raise DimensionError(
                f"{where}: {what} as a state must have shape ({system.nx},) "
                f"({', '.join(states)}), received {np.shape(point)}. Or give a setpoint {{output: value}}."
            )
        if not np.all(np.isfinite(x)):
            raise ConfigurationError(f"{where}: {what} must be finite, received {x.tolist()}.")
    if inputs is not None:
        u = _inputs(maps, inputs, what, where)
    check_not_singular(maps, x, what, p, dbar, where)
    z = np.asarray(maps.to_flat(x, dbar, p), dtype=float).reshape(-1)
    if u is None:
        return Conditions(z, np.zeros(system.nu), "state")
    v = np.asarray(maps.flat_input(x, u, dbar, p), dtype=float).reshape(-1)
    return Conditions(z, v, "state+input")


def check_not_singular(maps: FlatnessMaps, x: np.ndarray, what: str, p: np.ndarray, dbar: np.ndarray,
                       where: str = "plan_point_to_point") -> None:
    """A state where the decoupling matrix vanishes cannot start or end a plan through the flat output."""
    ver = maps.verification
    if maps.decoupling is None or not ver.decoupling_varies or not np.isfinite(ver.decoupling_box_max):
        return
    system = maps.system
    u_mid = np.array([0.5 * (float(s.range[0]) + float(s.range[1])) for s in system.inputs])
    B = np.asarray(maps.decoupling(x, u_mid, dbar, p), dtype=float).reshape(system.nu, system.nu)
    meas = (abs(float(B[0, 0])) if system.nu == 1 else float(np.linalg.svd(B, compute_uv=False)[-1])) \
        if np.all(np.isfinite(B)) else 0.0
    if meas <= ver.singular_tol * ver.decoupling_box_max:
        from flatmpc.errors import SingularityError

        xs = ", ".join(f"{n}={v:.6g}" for n, v in zip(system.state_names, x, strict=True))
        point = dict(zip(system.state_names, (float(v) for v in x), strict=True))
        raise SingularityError(
            f"{where}: the {what} state ({xs}) is a singular point of the flatness maps: the decoupling "
            f"matrix dy^(r)/du is {meas:.3g} there ({ver.decoupling_box_max:.3g} elsewhere in the box), so the inputs "
            "do not act on the flat outputs' highest derivatives and no plan through the flat outputs can start or "
            f"end there; a larger box does not help. Give a {what} state where the inputs act (e.g. with the "
            "actuated states away from that value), or bring the system there first with another controller.",
            point=point, value=meas / ver.decoupling_box_max,
        )


def check_in_box(maps: FlatnessMaps, cond: Conditions, what: str, box: dict[str, tuple[float, float]],
                 p: np.ndarray, dbar: np.ndarray, where: str = "plan_point_to_point") -> tuple[np.ndarray, np.ndarray]:
    """(x, u) of the end point, after checking both lie in the verification box (:func:`within_bound`).

    Raises
    ------
    ConfigurationError
        No state has the point's flat coordinates, or the state or input leaves the box by more than
        :data:`END_ROUNDING_TOL` of its width.
    SingularityError
        The input is 0/0 at the point: the decoupling matrix vanishes there.
    """
    system = maps.system
    z = cond.z
    try:
        x = np.asarray(maps.from_flat(z, dbar, p), dtype=float).reshape(-1)
        u = np.asarray(maps.input_map(x, cond.v, dbar, p), dtype=float).reshape(-1)
    except RuntimeError as exc:  # a Newton map that does not converge: far outside
        reraise_interrupt(exc)
        raise ConfigurationError(
            f"{where}: {what} has no state through the maps ({exc}); choose a point inside the "
            "verification box."
        ) from None
    zs = ", ".join(f"{n}={v:.4g}" for n, v in zip(maps.z_names, z, strict=True))
    if not np.all(np.isfinite(x)):
        raise ConfigurationError(
            f"{where}: no state has the {what}'s flat coordinates ({zs}) on the branch the maps were "
            f"verified on (the inverse state map finds no solution there: {maps.state_map_note}). Choose {what} "
            "inside the verification box (print(maps) shows it)."
        )
    if not np.all(np.isfinite(u)):  # 0/0 in the input map: a singular point says so, by name
        check_not_singular(maps, x, what, p, dbar, where)
    for sig, val in [*zip(system.states, x, strict=True), *zip(system.inputs, u, strict=True)]:
        lo, hi = box[sig.name]
        if not within_bound(float(val), lo, hi):
            raise ConfigurationError(
                f"{where}: {what} ({zs}) maps to {sig.name} = {val:.4g} {sig.unit}, outside the "
                f"verification box [{lo:g}, {hi:g}] {sig.unit} where the flatness maps are verified. Choose "
                f"{what} inside it, or derive the maps with a larger box and pass the same box= here."
            )
    return x, u


def not_at_rest_error(maps: FlatnessMaps, cond: Conditions, what: str, where: str = "plan") -> ConfigurationError:
    """The error for an end point in motion planned with ``after='hold'``."""
    moving = ", ".join(f"{n} = {val:.4g}" for n, val in cond.moving(maps))
    how = {"state": " (a state given without inputs has v = 0)",
           "state+input": " (the state and input given are no equilibrium)"}.get(cond.given, "")
    when = "after T" if what == "end" else "before t0"
    return PlanInputError(
        f"{where}: the {what} point is not at rest: {moving}{how}, so nothing can hold it {when} (a held point has "
        "every derivative of the flat outputs zero). Give an equilibrium (a setpoint, or a state and input at rest), "
        "or plan a motion that ends in motion with after='continue' (the flat chain continues with the last v) or "
        "after='end' (the plan ends at T; reading it later is an error)."
    )
