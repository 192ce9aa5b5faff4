"""Factories of MPC-DF from a scenario (the registry's ``"mpc-df"`` and ``"mpc-df-preview"``).

Call contract
-------------
``make_mpc_df(system, maps, scenario, **overrides)`` / ``make_mpc_df_preview(...)`` build the
:class:`~flatmpc.controllers.mpc_df.MPCDFOptions` from the scenario (Ts, Np, cost, v bounds,
reference, the prediction's hold from ``input_hold``: ``"u"`` for ``"zoh"``, re-discretized per step
with limits, ``hold_update_tol``; controller options, limits: input limits as ``u_min``/``u_max``, state limits as
soft rows, DAQP with a capped iteration count; with soft rows and a finite v box the terminal
cost ``"auto"``) merged with ``overrides`` (unknown names raise
UnknownOptionError), and return the controller; ``maps=None`` derives the maps.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from flatmpc.controllers.limits_support import soft_state_rows
from flatmpc.controllers.mpc_df.controller import MPCDFController
from flatmpc.controllers.mpc_df.ocp import linear_path
from flatmpc.controllers.mpc_df.options import (
    _LIMITED_HOLD_UPDATE_TOL,
    _LIMITED_MAX_ITER,
    _LIMITED_SOLVER,
    DisturbanceModel,
    MPCDFOptions,
    StateConstraint,
)
from flatmpc.errors import UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.scenario import Scenario
from flatmpc.system import FlatSystem

__all__ = ["make_mpc_df", "make_mpc_df_preview"]

def _options_from_scenario(system: FlatSystem, maps: FlatnessMaps, scenario: Scenario, model: DisturbanceModel,
                           key: str, overrides: Mapping[str, Any]) -> MPCDFOptions:
    vmin, vmax = scenario.v_bounds_array(system.nu)
    base: dict[str, Any] = {
        "Ts": scenario.Ts,
        "Np": scenario.Np,
        "Q": dict(scenario.cost.Q),
        "R": scenario.cost.R,
        "terminal": dict(scenario.cost.terminal) if scenario.cost.terminal is not None else None,
        "quantities": dict(scenario.cost.quantities),
        "v_min": tuple(vmin),
        "v_max": tuple(vmax),
        "disturbance_model": model,
        "reference": scenario.reference,
        # predict with the input the plant holds (.hold): u under the zero-order hold, v under the inner loop
        "prediction_hold": "u" if scenario.input_hold == "zoh" else "v",
    }
    limits = scenario.resolve_limits(system)
    limited = limits.has_input_limits or limits.soft
    if limited:
        base["solver"] = _LIMITED_SOLVER
    if limits.has_input_limits:
        base["u_min"], base["u_max"] = tuple(limits.u_lo), tuple(limits.u_hi)
    if limits.soft:
        base["soft_constraints"] = tuple(
            StateConstraint(a, lo, hi, name) for name, a, lo, hi, _ in soft_state_rows(system, limits)
        )
        base["soft_penalty"] = limits.soft_penalty
    given = {**dict(scenario.controller_options.get(key, {})), **overrides}
    if limits.soft and (np.any(np.isfinite(vmin)) or np.any(np.isfinite(vmax))):
        # soft rows against a v box: the horizon alone winds the chain up against the box (.terminal)
        base["terminal_cost"] = "auto"
    merged = {**base, **given}
    if limited and "max_iter" not in given:
        # a cold active-set solve needs about one iteration per QP variable (measured on highway_bump
        # with soft input rows: 40 at Np = 20 with 59 variables, 227 at Np = 100 with 299): twice the
        # horizon's v, input-limit rows and soft rows, at least _LIMITED_MAX_ITER, so that an
        # infeasible QP still stops early; Np is the merged one (an invalid one is MPCDFOptions' error)
        Np_ = merged["Np"]
        Np = int(Np_) if isinstance(Np_, (int, float)) and math.isfinite(Np_) and Np_ >= 1 else 1
        n_qp = Np * system.nu * (2 if limits.has_input_limits else 1) + Np * len(limits.soft)
        merged["max_iter"] = max(_LIMITED_MAX_ITER, 2 * n_qp)
    rows_left = (merged.get("u_min") is not None or merged.get("u_max") is not None
                 or bool(merged.get("soft_constraints")) or bool(merged.get("state_constraints")))
    linear = linear_path(system, maps, str(merged.get("state_map_path", "auto")))
    nonlinear_plan = not linear and merged.get("linearization", "auto") in ("auto", "plan") \
        and merged.get("hold_update_along", "plan") == "plan"
    if (rows_left and merged["prediction_hold"] == "u" and "hold_update_tol" not in given
            and (linear or nonlinear_plan)):
        # with limits left after the overrides the step runs in Python (QP rows) and the prediction decides the
        # violations:
        # re-discretize the u-held chain where the state moved its within-sample feedback (.prediction)
        merged["hold_update_tol"] = _LIMITED_HOLD_UPDATE_TOL
    valid = [f.name for f in dataclasses.fields(MPCDFOptions)]
    for k in merged:
        if k not in valid:
            raise UnknownOptionError(f"{key} option", k, valid)
    return MPCDFOptions(**merged)


def _maps(system: FlatSystem, maps: FlatnessMaps | None) -> FlatnessMaps:
    if maps is not None:
        return maps
    from flatmpc.flatness import derive_flatness

    return derive_flatness(system)


def make_mpc_df(system: FlatSystem, maps: FlatnessMaps | None, scenario: Scenario, **overrides: Any) -> MPCDFController:
    """MPC-DF as in the paper (``disturbance_model="paper"``) from the scenario's Ts, Np, Q, R, v bounds.

    ``overrides`` are :class:`MPCDFOptions` fields (e.g. ``solver="daqp"``); unknown names raise
    UnknownOptionError. ``maps=None`` derives them.
    """
    maps = _maps(system, maps)  # disturbance_model: "paper" unless the scenario's options or the overrides say
    opts = _options_from_scenario(system, maps, scenario, "paper", "mpc-df", overrides)
    return MPCDFController(system, maps, opts, name="mpc-df")


def make_mpc_df_preview(
    system: FlatSystem, maps: FlatnessMaps | None, scenario: Scenario, **overrides: Any
) -> MPCDFController:
    """MPC-DF with the previewed disturbance in the prediction (``n_preview = Np``)."""
    maps = _maps(system, maps)
    opts = _options_from_scenario(system, maps, scenario, "preview", "mpc-df-preview", overrides)
    return MPCDFController(system, maps, opts, name="mpc-df-preview")
