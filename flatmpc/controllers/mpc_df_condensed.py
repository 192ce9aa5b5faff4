"""Former location of :mod:`flatmpc.controllers.mpc_df.condensing`, kept importable (re-export only)."""

from flatmpc.controllers.mpc_df.condensing import (
    condensed_hessian,
    condensed_prediction,
    decision_scaling,
    quantity_prediction,
    stage_weights,
)

__all__ = ["condensed_hessian", "condensed_prediction", "decision_scaling", "quantity_prediction", "stage_weights"]
