"""What an MPC-DF controller carries from one step to the next: :class:`StepState`.

Call contract
-------------
``StepState()`` is the state of a freshly built or reset controller; the step (the Python
reference step or a C kernel's wrapper) updates it in place, and ``reset()`` replaces it with a
new one. It holds the step counter, whether there is a previous plan (the warm start and the
shifted plan of the fallback), the last status, QP result and applied input, the events and the
counters. The numeric buffers the step writes (the plan, v, u, z, gs) are the step's workspace,
not part of this record: they are zeroed on reset, and a C kernel holds them in its own memory.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.qp import QPResult

__all__ = ["StepState"]


@dataclasses.dataclass(slots=True, eq=False)
class StepState:
    """The runtime state of an MPC-DF step (module docstring).

    Attributes
    ----------
    k : int
        Steps since the reset.
    have_plan : bool
        There is a previous plan (the next step's warm start and shifted plan).
    sampled_plan : bool
        The previous plan came from the iterations on the plant's samples (:mod:`.iterated`): the
        next step continues from it without the chain's iterations.
    fallback_run : int
        Consecutive fallback steps (the shifted plan is applied for at most 3).
    u_last : numpy.ndarray or None
        The last applied u (nu,) [unit(u)]: the safe input of a later fallback.
    x_step : numpy.ndarray or None
        The measured state of the current step (nonlinear maps; the fallback's box test).
    dbar_step : numpy.ndarray or None
        The current step's dbar, with x_step (the fallback's diagnosis of a plan without a state).
    last_status : StepStatus
        The last step's status.
    last_v : numpy.ndarray or None
        The last step's v(k) (a view of the plan's first move) [unit(v)].
    last_qp : QPResult or None
        The last backend result (the Python step; the C steps build theirs on access).
    last_unconstrained : bool
        The last step took the unconstrained path (no backend call).
    last_iterations : int
        QP solves of the last step.
    events : list of ControllerEvent
        Everything noteworthy since the reset: fallbacks, recoveries, clips, singular points.
    n_qp, n_unconstrained, n_iterations, n_fallbacks, n_recoveries, n_hold_updates : int
        Counters since the reset: backend solves, unconstrained steps, QP solves of the
        linearization iterations, fallbacks, all-soft recoveries, re-discretizations of the hold.
    H_moved, H_pending : bool
        The running Hessian differs from the constructed one; the backend has not received it yet.
    qp_seconds : float
        Backend time of the current step [s] (the nonlinear path's timing breakdown).
    """

    k: int = 0
    have_plan: bool = False
    sampled_plan: bool = False
    fallback_run: int = 0
    u_last: np.ndarray | None = None
    x_step: np.ndarray | None = None
    dbar_step: np.ndarray | None = None
    last_status: StepStatus = StepStatus.OK
    last_v: np.ndarray | None = None
    last_qp: QPResult | None = None
    last_unconstrained: bool = False
    last_iterations: int = 0
    events: list[ControllerEvent] = dataclasses.field(default_factory=list)
    n_qp: int = 0
    n_unconstrained: int = 0
    n_iterations: int = 0
    n_fallbacks: int = 0
    n_recoveries: int = 0
    n_hold_updates: int = 0
    H_moved: bool = False
    H_pending: bool = False
    qp_seconds: float = 0.0
