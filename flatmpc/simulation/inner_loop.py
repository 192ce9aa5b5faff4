"""Plant != model under the inner loop: the flatness input map evaluated on the controller's model parameters.

Call contract
-------------
``_inner_loop_model(system, options, p_vec, model_p) -> SimulationOptions``: ``options`` itself
when ``model_p`` is None or equal to the plant's ``p_vec``; else a copy whose ``maps.input_map``
has the parameters fixed to ``model_p`` (its inputs x, v, dbar and p keep their names, p is then
ignored), so the inner loop applies the input the controller's model computes. DimensionError
when ``model_p`` is not of shape (np,).
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np

from flatmpc.errors import DimensionError, reraise_interrupt
from flatmpc.simulation.options import SimulationOptions
from flatmpc.system import FlatSystem


def _inner_loop_model(
    system: FlatSystem, options: SimulationOptions, p_vec: np.ndarray, model_p: np.ndarray | None
) -> SimulationOptions:
    """Options whose maps' input map uses the model's parameters, not the plant's (plant != model)."""
    if model_p is None:
        return options
    mp = np.asarray(model_p, dtype=float).reshape(-1)
    if mp.shape != (system.n_p,):
        raise DimensionError(
            f"simulate: model_p must have shape ({system.n_p},) ({', '.join(system.parameter_names)}), "
            f"received {np.shape(model_p)}."
        )
    if np.array_equal(mp, p_vec):
        return options
    maps = options.maps
    assert maps is not None  # inner_loop needs maps (SimulationOptions)
    f = maps.input_map
    for sym in (ca.SX, ca.MX):
        try:
            args = [sym.sym(f.name_in(i), f.size1_in(i), f.size2_in(i)) for i in range(f.n_in())]
            out = f(*args[:3], ca.DM(mp))
            break
        except (RuntimeError, NotImplementedError, TypeError) as exc:
            reraise_interrupt(exc)
            if sym is ca.MX:
                raise
    fixed = ca.Function(f"{f.name()}_model", args, [out], [f.name_in(i) for i in range(f.n_in())], [f.name_out(0)])
    return dataclasses.replace(options, maps=dataclasses.replace(maps, input_map=fixed))
