"""The :class:`~flatmpc.simulation.result.SimulationResult` of a run, assembled from the loop's buffers.

Call contract
-------------
* ``_build_result(system, controller, Ts, t_grid, x_log, u_log, v_log, d_log, status, times, p_vec,
  sim_events, options, disturbance, n, wall_start, diverged, plant_eval)``: the log of the first n
  steps (copies: x (n+1, nx), u (n, nu), v (n, nu) or None, d (n+1, 3, nd)), the quantities at
  (x_k, u_k, d_k), k < n, in one mapped call, the controller's events up to step n and the loop's
  sorted by step, and the metadata (integrator, hold, disturbance, wall time since
  ``wall_start``, units, how the controller ran).
* ``_with_casadi_lines(res, lines)``: ``res`` with what CasADi wrote during the loop in
  ``metadata["casadi_messages"]`` (unchanged without any).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from flatmpc.controllers.base import Controller, ControllerEvent
from flatmpc.roads.base import Disturbance
from flatmpc.simulation.options import SimulationOptions
from flatmpc.simulation.result import SimulationResult
from flatmpc.system import FlatSystem


def _with_casadi_lines(res: SimulationResult, lines: list[str]) -> SimulationResult:
    """``res`` with what CasADi wrote to stderr during the loop in ``metadata["casadi_messages"]`` (if any)."""
    if not lines:
        return res
    return dataclasses.replace(res, metadata={**res.metadata, "casadi_messages": list(lines)})


def _build_result(
    system: FlatSystem,
    controller: Controller,
    Ts: float,
    t_grid: np.ndarray,
    x_log: np.ndarray,
    u_log: np.ndarray,
    v_log: np.ndarray | None,
    d_log: np.ndarray,
    status: np.ndarray,
    times: np.ndarray,
    p_vec: np.ndarray,
    sim_events: list[ControllerEvent],
    options: SimulationOptions,
    disturbance: Disturbance | None,
    n: int,
    wall_start: float,
    diverged: bool,
    plant_eval: str,
) -> SimulationResult:
    wall = time.perf_counter() - wall_start
    x = x_log[: n + 1].copy()
    u = u_log[:n].copy()
    nq = len(system.quantities)
    if n and nq:
        qf = system.quantities_function.map(n)
        q = np.array(qf(x[:n].T, u.T, d_log[:n, 0, :].T, p_vec)).T.reshape(n, nq)
    else:
        q = np.zeros((n, nq))
    events = [e for e in controller.events if e.step <= n] + sim_events
    events.sort(key=lambda e: e.step)
    meta: dict[str, Any] = {
        "integrator": options.integrator,
        "substeps": options.substeps,
        "input_hold": options.input_hold,
        "disturbance": None if disturbance is None else disturbance.name,
        "wall_time": wall,
        "diverged": diverged,
        "plant_eval": plant_eval,
        "state_units": [sg.unit for sg in system.states],
        "input_units": [sg.unit for sg in system.inputs],
        "disturbance_units": [sg.unit for sg in system.disturbances],
    }
    # how the controller ran its steps, where it says (MPC-DF: "c" or "python", why not "c" under engine="auto",
    # the QP backend in use, the input its prediction holds, "v" or "u", where it re-evaluates a u-held
    # prediction's feedback, "plan" or "state", and the terminal weight its horizon ends with)
    for key, attr in (("controller_engine", "engine"), ("controller_engine_reason", "engine_reason"),
                      ("controller_solver", "solver_name"), ("controller_prediction_hold", "prediction_hold"),
                      ("controller_hold_update", "hold_update"),
                      ("controller_terminal_cost", "terminal_cost"),
                      ("controller_terminal_option", "terminal_option")):
        val = getattr(controller, attr, None)
        if isinstance(val, str):
            meta[key] = val
    meta["controller_n_preview"] = int(getattr(controller, "n_preview", 0) or 0)  # disturbance samples it reads ahead
    penalty = getattr(getattr(controller, "options", None), "soft_penalty", None)  # a controller that takes soft limits
    if isinstance(penalty, tuple) and len(penalty) == 2:
        meta["controller_soft_penalty"] = [float(v) for v in penalty]
    warn = getattr(controller, "sample_time_warning", None)  # a law too fast for this Ts (DF-FF's poles)
    if callable(warn) and (text := warn(Ts)) is not None:
        meta["controller_warning"] = text
    return SimulationResult(
        system_name=system.name,
        controller_name=controller.name,
        Ts=Ts,
        t=t_grid[: n + 1].copy(),
        x=x,
        u=u,
        v=None if v_log is None else v_log[:n].copy(),
        d=d_log[: n + 1].copy(),
        q=q,
        step_time=times[:n] * 1e-9,
        status=status[:n].copy(),
        events=tuple(events),
        state_names=system.state_names,
        input_names=system.input_names,
        disturbance_names=system.disturbance_names,
        quantity_names=system.quantity_names,
        quantity_units=tuple(q_.unit for q_ in system.quantities),
        p=p_vec.copy(),
        metadata=meta,
    )
