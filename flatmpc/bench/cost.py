"""The closed-loop cost J of a bench run: the number ``flatmpc compare`` prints for the same run.

Call contract: ``run_cost(exp, result) -> float``: :func:`flatmpc.metrics.closed_loop_cost` of
``result`` with the experiment's scenario Q, R and quantity weights, v = flat_input along the
logged run, and the error to the scenario's reference (as :mod:`flatmpc.compare.run` computes
it); NaN for a run without steps or a model without flatness maps.
"""

from __future__ import annotations

import math
from typing import Any

from flatmpc.metrics import closed_loop_cost

__all__ = ["run_cost"]


def run_cost(exp: Any, result: Any) -> float:
    """J of one closed-loop run (module docstring).

    Parameters
    ----------
    exp : flatmpc.Experiment
        The experiment the run belongs to (scenario cost, maps).
    result : flatmpc.simulation.SimulationResult
        The logged run.

    Returns
    -------
    float
        J [cost units of the scenario's weights], NaN without steps or maps.
    """
    maps = exp.maps
    if maps is None or not result.n_steps:
        return math.nan
    from flatmpc.compare.run import flat_input_along

    sc, system = exp.scenario, exp.system
    Q = sc.cost.Q_matrix(system.state_names) + 0.0
    R = sc.cost.R_matrix(system.nu)
    return float(closed_loop_cost(result, Q, R, v=flat_input_along(maps, result),
                                  quantity_weights=dict(sc.cost.quantities), reference=sc.reference, maps=maps))
