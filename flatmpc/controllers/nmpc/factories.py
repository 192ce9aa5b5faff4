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


def _options_from_scenario(
    system: FlatSystem, scenario: Scenario, solver: NMPCSolver, overrides: Mapping[str, Any]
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
    return NMPCController(system, maps, _options_from_scenario(system, scenario, "ipopt", overrides))


def make_nmpc_sqp(
    system: FlatSystem, maps: FlatnessMaps, scenario: Scenario, **overrides: Any
) -> NMPCController:
    """NMPC with sqpmethod (+ qrqp, one real-time iteration by default) from a scenario.

    ``overrides`` are NMPCOptions fields (e.g. ``max_sqp_iter=50`` to converge, ``qpsol="osqp"``).
    """
    return NMPCController(system, maps, _options_from_scenario(system, scenario, "sqp", overrides))
