"""The run's time grid and the disturbance sampled on it, for the controller and for the plant.

Call contract
-------------
* ``_steps(duration, Ts) -> N``: the number of control steps; ConfigurationError unless Ts > 0,
  duration > 0 and duration a whole number of steps.
* ``_evaluate(disturbance, nd, t, order)``: d and its derivatives 0..order at times t, shape
  (len(t), order + 1, nd), checked finite and of that shape; zeros without a disturbance.
* ``_backward_differences(disturbance, nd, t, Ts, n_orders, d0)``: d and its backward-difference
  derivatives on the grid, shape (len(t), n_orders, nd) (``disturbance_derivatives=
  "backward_difference"``).
* ``_plant_disturbance(plant, disturbance, nd, t_grid, N, Ts)``: the plant step's disturbance
  input for each of the N steps: (N, stage_orders*nd, S) at the RK4 stage times, or
  (N, nd, 2K) with d .. d^(K-1) at both ends of the step for CVODES's Hermite polynomial; the
  samples at a step's ends are taken ``_INSIDE`` Ts inside it.
* ``_readonly(a)``: a read-only view of a buffer (what the controller is given).
"""

from __future__ import annotations

import math

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError
from flatmpc.roads.base import Disturbance
from flatmpc.simulation.plant import PlantStep

_INSIDE = 1e-9
"""Offset [in Ts] of the disturbance samples at the ends of a step: d is evaluated at t_k + 1e-9 Ts
and t_k+1 - 1e-9 Ts, so a road with a breakpoint on the grid (the paper's profile at 3.5, 5, ...
s) gives each step its one-sided limits from inside the step."""


def _steps(duration: float, Ts: float) -> int:
    if not (isinstance(Ts, (int, float)) and math.isfinite(Ts) and Ts > 0):
        raise ConfigurationError(f"simulate: Ts must be a finite sample time > 0 [s], received {Ts!r}.")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ConfigurationError(f"simulate: duration must be finite and > 0 [s], received {duration!r}.")
    n = round(duration / Ts)
    if n < 1 or abs(n * Ts - duration) > 1e-9 * max(1.0, duration):
        raise ConfigurationError(
            f"simulate: duration must be a whole number of sample times; received duration = {duration} s "
            f"and Ts = {Ts} s ({duration / Ts:.6g} steps). Give e.g. duration = {max(n, 1) * Ts:g} s."
        )
    return n


def _evaluate(disturbance: Disturbance | None, nd: int, t: np.ndarray, order: int) -> np.ndarray:
    """d and its derivatives 0..order at times t, shape (len(t), order + 1, nd); zeros without a disturbance."""
    if disturbance is None or nd == 0:
        return np.zeros((t.size, order + 1, nd))
    vals = np.asarray(disturbance.evaluate(t, order), dtype=float)
    if vals.shape != (t.size, order + 1, nd):
        raise DimensionError(
            f"disturbance {getattr(disturbance, 'name', '?')!r}.evaluate(t, {order}): expected shape "
            f"({t.size}, {order + 1}, {nd}), received {vals.shape}. See flatmpc.roads.base for the contract."
        )
    if not np.all(np.isfinite(vals)):
        raise ConfigurationError(
            f"disturbance {getattr(disturbance, 'name', '?')!r} returned non-finite values on "
            f"[{t.min():g}, {t.max():g}] s; a disturbance must be finite everywhere (flat outside its data)."
        )
    return vals


def _backward_differences(
    disturbance: Disturbance | None, nd: int, t: np.ndarray, Ts: float, n_orders: int, d0: np.ndarray
) -> np.ndarray:
    """d and its backward-difference derivatives on the grid t, shape (len(t), n_orders, nd).

    Order j at sample k is the j-th backward difference of d(k), ..., d(k - j) divided by Ts^j
    (the paper's zrd and zr2d for j = 1, 2); samples before t = 0 come from the profile itself.
    """
    m = n_orders - 1
    before = _evaluate(disturbance, nd, t[0] - Ts * np.arange(m, 0, -1), 0)[:, 0, :]  # d(-m Ts) .. d(-Ts)
    h = np.concatenate([before, d0], axis=0)  # (m + nt, nd)
    out = np.empty((t.size, n_orders, nd))
    out[:, 0, :] = d0
    diff = h
    for j in range(1, n_orders):
        diff = (diff[1:] - diff[:-1]) / Ts  # j-th backward difference, aligned to its last sample
        out[:, j, :] = diff[m - j :]
    return out


def _readonly(a: np.ndarray) -> np.ndarray:
    view = a.view()
    view.flags.writeable = False
    return view


def _plant_disturbance(plant: PlantStep, disturbance: Disturbance | None, nd: int, t_grid: np.ndarray, N: int,
                       Ts: float) -> np.ndarray:
    """The plant step's disturbance input for each step (module docstring), C-contiguous."""
    if plant.stage_offsets is not None:
        offs = plant.stage_offsets.copy()
        offs[0] += _INSIDE * Ts  # one-sided values inside the step (module docstring)
        offs[-1] -= _INSIDE * Ts
        st = (t_grid[:N, None] + offs[None, :]).reshape(-1)
        so = plant.stage_orders
        sv = _evaluate(disturbance, nd, st, max(so - 1, 0))[:, :so, :]  # (N*S, so, nd)
        S = plant.stage_offsets.size
        # (N, S, so*nd) derivative-major per stage -> (N, so*nd, S) as the plant input wants
        dist = np.ascontiguousarray(sv.reshape(N, S, so * nd).transpose(0, 2, 1))
    else:
        K = plant.hermite_orders
        ends = _evaluate(disturbance, nd, np.concatenate([t_grid[:N] + _INSIDE * Ts, t_grid[1 : N + 1] - _INSIDE * Ts]),
                         K - 1)
        a = ends[:N].transpose(0, 2, 1)  # (N, nd, K): right limits at t_k
        b = ends[N:].transpose(0, 2, 1)  # left limits at t_k+1
        dist = np.ascontiguousarray(np.concatenate([a, b], axis=2))  # (N, nd, 2K)
    return dist
