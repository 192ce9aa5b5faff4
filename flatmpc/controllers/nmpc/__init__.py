"""NMPC on the full nonlinear model: the reference MPC-DF is measured against.

The optimal-control problem is the one MPC-DF solves, posed on the nonlinear model instead of
the Brunovsky chain: multiple shooting over ``Np`` steps, the input u held over each step
(zero-order hold, as the plant applies it) and the plant's own integrator (RK4 with the same
substeps, :func:`flatmpc.simulation.integrator.rk4_symbolic`), so the prediction *is* the
simulated plant whenever the disturbance preview is exact.

Optimal-control problem (at time t, measured x, dbar and preview)
-----------------------------------------------------------------
::

    min_{X, U}   sum_{k=1..Np} x_k' Q x_k  +  sum_{k=0..Np-1} (v_k' R v_k + q_k' W q_k)  +  x_Np' P x_Np
    s.t.         x_0 = x
                 x_{k+1} = RK4(x_k, u_k, d_stages_k),            k = 0 .. Np-1
                 v_k = flat_input(x_k, u_k, dbar_k)              (the derived map)
                 v_min <= v_k <= v_max   (bound_on="v" or "both")
                 u_min <= u_k <= u_max   (bound_on="u" or "both")

with ``P`` the terminal weight and ``q_k = quantity(x_k, u_k, d_k)`` the system's weighted named
quantities (``quantity_weights``, W diagonal) at the nodes, d_k the disturbance at t + k Ts
(``dbar_nodes[:nd, k]``): the stage k of the input held over [t_k, t_k+1), as the simulator logs
them and as MPC-DF weighs them. The state cost starts at x_1 (x_0 is fixed, its cost a
constant), as MPC-DF's prediction ``x(k+1) .. x(k+Np)``.

Disturbance in the prediction
-----------------------------
``dbar_k`` is the disturbance and its derivatives at t + k Ts: ``dbar`` for k = 0 and
``preview[k - 1]`` for k = 1 .. Np (``preview=True``, n_preview = Np). RK4 also needs d at the
stage times ``t_k + stage_offsets(Ts, substeps)`` inside each interval; these are obtained by
**cubic Hermite interpolation** from d and d' at both interval ends (exact for cubic roads such
as the paper's bump segments, error <= Ts^4 max|d''''| / 384 otherwise), so the controller asks
the simulator for at least two derivative orders (``n_dbar_orders = max(2, maps.n_dbar_orders)``)
and needs no finer preview. The interpolation is part of the NLP graph (the nodes are NLP
parameters), so the per-step work is filling the parameter vector. With ``preview=False`` the
road is extrapolated from the measured dbar by its Taylor polynomial (exact for a road that is
locally quadratic in time) and n_preview = 0.

References (``reference=``, :mod:`flatmpc.references`)
-----------------------------------------------------
With a reference the stage cost weighs ``x_k - x_ref_k`` (k = 1..Np, terminal at Np) and
``v_k - v_ref_k`` (k = 0..Np-1), read at t + k Ts over the whole horizon, with
``x_ref_k = from_flat(z_ref_k, dbar_k)`` at the disturbance nodes (one map call per new point,
:class:`~flatmpc.references.base.ReferenceStates`); x_ref and v_ref are NLP parameters (built
only when a reference is given, so regulation keeps its graph). A cold start (first step, or
``warm_start=False``) begins on the reference: X = x_ref (x_0 = x) and v = v_ref (u = u_ref
for ``decision="u"``), and the decision scales are taken at the reference's state at t = 0, so
a reference where the maps are singular at x = 0 works. Weighted quantities stay absolute.

Scaling
-------
The decision variables are scaled internally by the magnitude of each signal's declared range
(``Signal.range``), the shooting gaps by the state scales and v by its bound, so that IPOPT
and the SQP's QPs see O(1) numbers (the quarter car mixes metres and kilonewtons).

Solvers
-------
``solver="ipopt"``: the reference, tight tolerance (``tol`` 1e-10 by default), warm-started
from the shifted previous primal and dual solution (``warm_start_init_point``).
``solver="sqp"``: CasADi ``sqpmethod`` with the exact Hessian (``convexify_strategy`` left
unset: on this problem 'regularize' over-damps and 'eigen-clip' can abort silently), a solve that
fails retried from the same guess with the cost's Gauss-Newton Hessian (``hessian="auto"``; its
QPs are convex where a model's non-convex forces make the exact one's indefinite), and a
CasADi QP solver ``qpsol``: ``"qrqp"`` (active set, default), ``"osqp"`` (ADMM; its tolerance is
set from ``qp_tol``, CasADi's ``warm_start_primal``/``warm_start_dual`` are used since OSQP's own
``warm_start`` option is rejected; tolerances looser than 1e-6 visibly degrade control) or
``"proxqp"``. ``max_sqp_iter=1`` is the real-time-iteration flavour (one QP per step from the
shifted solution, no line search, as acados' SQP-RTI); larger values iterate to convergence.

Decision variables
------------------
By default (``decision="auto"``, explicit input map) the NLP optimizes v_k and applies
u_k = input_map(x_k, v_k, dbar_k), held over the step: the same OCP (flat_input and input_map
are inverse at fixed x, dbar), but v bounds become simple bounds and the Hessian's input block
is R itself. In (x, u) the quarter-car problem is badly conditioned (v moves by ~6e3 per newton
of u and by ~1e9 per metre of wheel travel) and qrqp cycles on the linearized v constraints
(20 ms per QP measured); with v as the decision one RTI step takes ~0.7 ms. ``decision="u"``
keeps u (required for rootfinder input maps) with v = flat_input(x_k, u_k, dbar_k).

Per-step status
---------------
Every step checks the solver's ``stats()`` (of the buffer's memory) and the scaled constraint
violation of the returned point: ``success`` gives :attr:`StepStatus.OK`; IPOPT's
"acceptable", iteration-limit or "search direction too small" exits with a finite point within
``feasibility_tol`` give ``INACCURATE``; sqpmethod's "search direction too small" (the QP step
vanished) within ``feasibility_tol`` is OK, its iteration limit INACCURATE, except for the
real-time iteration (``max_sqp_iter == 1``), where one iteration is the design: OK when the
shooting gap is within ``rti_feasibility_tol``. sqpmethod does not report a failed QP (an
infeasible QP ends as "Maximum_Iterations_Exceeded" with a garbage step, measured), which is
why the violation is always checked. Anything else (solver error, non-finite numbers,
infeasible point) applies the **shifted previous plan** (``StepStatus.FALLBACK`` plus a
:class:`ControllerEvent`) while that plan still covers the step; before any plan, and once it is
Np steps old, the **safe input** u = input_map(x, v_ref) clipped to the limits; u is never
non-finite. Where the decoupling matrix is singular the input map has no value, so an input it
computed (every u with ``decision="v"``, the safe input) is replaced by the last applied one (a
``"singular"`` event); with ``decision="u"`` a solved u is the NLP's own and is applied there as
it is (clipped), so a plant that starts on its singular set (a series-wound motor at zero
current) can leave it. With ``decision="v"`` the NLP itself evaluates u_0 = input_map(x, v_0) at
the measured state and fails there; that step's event names the state and advises ``decision="u"``.
:meth:`NMPCController.describe` counts the fallbacks (and the CLI warns,
:func:`flatmpc.controllers.registry.fallback_warning`).

With ``solver="sqp"`` and ``max_sqp_iter < cold_sqp_iter`` a second, converging sqpmethod (line
search, ``cold_sqp_iter`` iterations) runs on a cold start and on the step after a fallback, and
retries in the same step a short solve that was rejected: a real-time iteration is only
trustworthy from a converged plan (from rest, one Newton step left a 2e-2 shooting gap and every
step of a pendulum run fell back).

Package layout
--------------
:mod:`~flatmpc.controllers.nmpc.options` (:class:`NMPCOptions`, validated),
:mod:`~flatmpc.controllers.nmpc.transcription` (the NLP: multiple shooting, cost, bound rows,
soft-limit slacks, rollout), :mod:`~flatmpc.controllers.nmpc.disturbance` (Hermite and Taylor
disturbance nodes), :mod:`~flatmpc.controllers.nmpc.solvers` (IPOPT / sqpmethod options, buffers,
one solve and its status), :mod:`~flatmpc.controllers.nmpc.initial_guess` (warm and cold starts),
:mod:`~flatmpc.controllers.nmpc.buffers` (buffered nlpsol, vector layouts),
:mod:`~flatmpc.controllers.nmpc.controller` (:class:`NMPCController`: step, fallback, events) and
:mod:`~flatmpc.controllers.nmpc.factories` (:func:`make_nmpc_ipopt`, :func:`make_nmpc_sqp`).
"""

from flatmpc.controllers.nmpc.buffers import _BufferedSolver as _BufferedSolver
from flatmpc.controllers.nmpc.buffers import _Layout as _Layout
from flatmpc.controllers.nmpc.controller import NMPCController
from flatmpc.controllers.nmpc.disturbance import _hermite_weights as _hermite_weights
from flatmpc.controllers.nmpc.disturbance import _taylor_matrices as _taylor_matrices
from flatmpc.controllers.nmpc.factories import _options_from_scenario as _options_from_scenario
from flatmpc.controllers.nmpc.factories import make_nmpc_ipopt, make_nmpc_sqp
from flatmpc.controllers.nmpc.options import BoundOn, Decision, NMPCOptions, NMPCQPSolver, NMPCSolver
from flatmpc.controllers.nmpc.options import _ArrayLike as _ArrayLike
from flatmpc.controllers.nmpc.options import _bounds_pairs as _bounds_pairs
from flatmpc.controllers.nmpc.options import _check_choice as _check_choice
from flatmpc.controllers.nmpc.options import _readonly as _readonly
from flatmpc.controllers.nmpc.options import _square as _square
from flatmpc.controllers.nmpc.transcription import _signal_scale as _signal_scale

__all__ = [
    "BoundOn",
    "Decision",
    "NMPCController",
    "NMPCOptions",
    "NMPCQPSolver",
    "NMPCSolver",
    "make_nmpc_ipopt",
    "make_nmpc_sqp",
]
