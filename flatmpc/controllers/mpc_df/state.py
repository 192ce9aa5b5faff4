"""What an MPC-DF controller carries from one step to the next: :class:`StepState` and :class:`Workspace`.

Call contract
-------------
``StepState()`` is the state of a freshly built or reset controller; the step (the Python
reference step or a C kernel's wrapper) updates it in place, and ``reset()`` replaces it with a
new one. It holds the step counter, whether there is a previous plan (the warm start and the
shifted plan of the fallback), the last status, QP result and applied input, the events and the
counters.

``Workspace`` names the numeric buffers the step writes in place (the plan, v, u, z, gs, the previewed
dbar, g0s). It is frozen: which memory backs each buffer is decided at construction, numpy arrays of
its own (:meth:`Workspace.zeros`), then the step function's (linear state maps, :mod:`.hot_path`) or a
C kernel's (:mod:`.c_engine`), each a new record (:meth:`Workspace.bound`). The buffers are zeroed on
reset.

Shapes: ``plan`` (Np nu,) [unit(v)], ``v`` its first move (a view), ``u`` (nu,) [unit(u)], ``z`` (nz,),
``gs`` (Np nu,), ``dpred`` (Np n_dbar,), ``g0s`` (Np nu,) or None.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.qp import QPResult

__all__ = ["StepState", "Workspace"]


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
    u_out : numpy.ndarray or None
        The buffer holding the last returned u (None before a step).
    pred_cache : tuple or None
        The nonlinear path's prediction at this step's S: ``(S, W3, free)`` (:mod:`.nonlinear`), None when S,
        z or the running terms moved.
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
    u_out: np.ndarray | None = None
    pred_cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    H_moved: bool = False
    H_pending: bool = False
    qp_seconds: float = 0.0


@dataclasses.dataclass(frozen=True, eq=False)
class Workspace:
    """The buffers a step writes in place (module docstring)."""

    plan: np.ndarray
    v: np.ndarray
    u: np.ndarray
    z: np.ndarray
    gs: np.ndarray
    dpred: np.ndarray
    g0s: np.ndarray | None = None

    @classmethod
    def zeros(cls, nz: int, nu: int, NU: int, n_dpred: int) -> Workspace:
        """Numpy buffers of its own, zero."""
        plan = np.zeros(NU)
        return cls(plan=plan, v=plan[:nu], u=np.zeros(nu), z=np.zeros(nz), gs=np.zeros(NU), dpred=np.zeros(n_dpred))

    def bound(self, **buffers: np.ndarray) -> Workspace:
        """A new record with ``buffers`` (by field name) in place of these; v is the plan's first move."""
        if "plan" in buffers:
            buffers = {**buffers, "v": buffers["plan"][: self.v.size]}
        return dataclasses.replace(self, **buffers)

    def clear(self) -> None:
        """Zero the buffers a reset restores (the plan, z, gs and the previewed dbar)."""
        self.z[:] = 0.0
        self.gs[:] = 0.0
        self.dpred[:] = 0.0
        self.plan[:] = 0.0
