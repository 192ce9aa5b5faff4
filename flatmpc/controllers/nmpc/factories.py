"""Factories: NMPC-IPOPT and NMPC-SQP from a scenario (the registry's ``nmpc-ipopt``, ``nmpc-sqp``).

Call contract: ``make_nmpc_ipopt(system, maps, scenario, **overrides)`` and ``make_nmpc_sqp(...)``
return an :class:`~flatmpc.controllers.nmpc.NMPCController`; the scenario gives Q, R, terminal,
quantity weights, Ts [s], Np, v bounds, input limits, soft limits and the reference, and
``overrides`` are :class:`~flatmpc.controllers.nmpc.NMPCOptions` fields (unknown names raise
:class:`~flatmpc.errors.UnknownOptionError`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import fields
from typing import Any

import numpy as np

from flatmpc.controllers.nmpc.controller import NMPCController
from flatmpc.controllers.nmpc.options import NMPCOptions, NMPCSolver
from flatmpc.errors import UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.scenario import Scenario
from flatmpc.system import FlatSystem


def _starts_singular(system: FlatSystem, maps: FlatnessMaps, scenario: Scenario) -> bool:
    """Whether the scenario's initial state is on the singular set of the decoupling, or where it is not finite (at
    u the limits' midpoint or 0, and at each finite limit; dbar = 0): there the v-parametrized NLP's
    u_0 = input_map(x_0, v_0) is undefined or its derivatives are (a valve heating as sqrt(u), started closed: IPOPT
    stopped at 'Invalid_Number_Detected' on every step, the valve never opened)."""
    from flatmpc.controllers.input_guard import InputGuard

    if scenario.initial_state != "given" or maps.decoupling is None:
        return False
    limits = scenario.resolve_limits(system)
    lo, hi = (np.asarray(b, dtype=float) for b in (limits.u_lo, limits.u_hi))
    both = np.isfinite(lo) & np.isfinite(hi)
    u0 = np.clip(np.zeros_like(lo), lo, hi)
    u0[both] = 0.5 * (lo[both] + hi[both])
    guard = InputGuard(system, maps, None, None, "nmpc", fast_mode="buffer")
    x0, d0 = system.state_vector(scenario.x0), np.zeros(maps.n_dbar)
    at_limits = [np.where(np.isfinite(b), b, u0) for b in (lo, hi)]
    return any(bool(guard.singular(x0, u, d0)) for u in (u0, *at_limits))


def _options_from_scenario(
    system: FlatSystem, scenario: Scenario, solver: NMPCSolver, overrides: Mapping[str, Any],
    maps: FlatnessMaps | None = None,
) -> NMPCOptions:
    cost = scenario.cost
    base: dict[str, Any] = {
        "Q": cost.Q_matrix(system.state_names),
        "R": cost.R_matrix(system.nu),
        "terminal": cost.terminal_matrix(system.state_names) if cost.terminal is not None else None,
        "quantity_weights": dict(cost.quantities),
        "Ts": scenario.Ts,
        "Np": scenario.Np,
        "solver": solver,
        "reference": scenario.reference,
    }
    lo, hi = scenario.v_bounds_array(system.nu)
    base["v_bounds"] = np.column_stack([lo, hi])
    name = f"nmpc-{solver}"
    limits = scenario.resolve_limits(system)
    if limits.has_input_limits:  # with v bounds too: both, as MPC-DF
        both = bool(np.any(np.isfinite(lo)) or np.any(np.isfinite(hi)))
        base.update(bound_on="both" if both else "u", u_bounds=np.column_stack([limits.u_lo, limits.u_hi]))
        if not both:
            base["v_bounds"] = (-math.inf, math.inf)
    if limits.soft:
        base.update(soft_limits=limits.soft, soft_penalty=limits.soft_penalty)
    base.update(dict(scenario.controller_options.get(name, {})))
    base.update(overrides)
    if base.get("decision", "auto") == "auto" and maps is not None and _starts_singular(system, maps, scenario):
        base["decision"] = "u"  # u_0 = input_map(x_0, v_0) is undefined there: the NLP optimizes u itself
    if base.get("bound_on", "v") == "u" and "v_bounds" not in overrides:
        base["v_bounds"] = (-math.inf, math.inf)
    valid = {f.name for f in fields(NMPCOptions)}
    unknown = [k for k in base if k not in valid]
    if unknown:
        raise UnknownOptionError(f"{name} option", unknown[0], sorted(valid))
    return NMPCOptions(**base)


def make_nmpc_ipopt(
    system: FlatSystem, maps: FlatnessMaps, scenario: Scenario, **overrides: Any
) -> NMPCController:
    """NMPC with IPOPT from a scenario (Q, R, terminal, v_bounds, Np, Ts); ``overrides`` are NMPCOptions fields.

    With ``bound_on="u"`` the scenario's v bounds are dropped (give ``u_bounds``).
    """
    return NMPCController(system, maps, _options_from_scenario(system, scenario, "ipopt", overrides, maps))


def make_nmpc_sqp(
    system: FlatSystem, maps: FlatnessMaps, scenario: Scenario, **overrides: Any
) -> NMPCController:
    """NMPC with sqpmethod (+ qrqp, one real-time iteration by default) from a scenario.

    ``overrides`` are NMPCOptions fields (e.g. ``max_sqp_iter=50`` to converge, ``qpsol="osqp"``).
    """
    return NMPCController(system, maps, _options_from_scenario(system, scenario, "sqp", overrides, maps))
