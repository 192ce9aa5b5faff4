"""MPC-DF: MPC on the flat chain of integrators with the condensed QP (paper eqs. 8-15).

Call contract
-------------
``MPCDFController(system, maps, options, p=None)`` does all the work once: (Ad, Bd) of the chain
over one sample under ``prediction_hold`` (:mod:`.hold`: ``"v"``, the paper's exact ZOH of the
Brunovsky chain ``maps.brunovsky_discrete(Ts)``; ``"u"``, the chain with the plant's u held, plus
the drift of the previewed disturbance over each sample), Phi and Psi (:mod:`.condensing`,
:mod:`.prediction`), the cost
matrices H, F, G and their scaled forms, and one QP backend set up with the constant scaled
Hessian and box (:func:`flatmpc.qp.make_qp_solver`). Per ``step(t, x, dbar, preview)``:

1. flat coordinates: ``state_map_kind == "linear"``: ``z = M x + N dbar + z_0`` with M, N the
   (constant) Jacobians of ``to_flat``, no CasADi call. Otherwise one
   :class:`~flatmpc.compiled.fast.FastFunction` call returns z and the Jacobians of
   ``to_flat`` at (x, dbar); the state map is linearized there by the inverse-function
   theorem, ``S = (dz/dx)^-1``, ``Dr = -S dz/ddbar``, and H is rebuilt (and passed to the
   solver) when S moved by more than ``hessian_update_tol`` (relative, max-norm).
2. the predicted states ``x_i = S Z_i + c_i``, i = 1..Np, where
   ``"paper"``: ``c_i = 0`` for a linear map (the paper drops Dr), ``x - S z - Dr dbar`` when
   linearized (the same prediction with the disturbance set to zero), ``x - S z`` (the current dbar
   held) when a reference on a nonlinear map holds it in x_ref too, so that the two see the same
   disturbance and a constant one leaves no offset;
   ``"preview"``: ``c_i = Dr dbar_i`` with dbar_i = ``preview[i-1]`` (plus ``x - S z - Dr dbar``
   when linearized).
3. the scaled linear term ``gs = Dv (F z + G dbar_pred) / c`` into a preallocated buffer, one
   solve, ``v(k) = Dv_0 Vs_0`` [unit of y^(r)].
4. ``u = input_map(x, v(k), dbar)`` through a FastFunction (paper eq. 15 for the quarter car).

Nonlinear state maps with rows (limits): ``linearization="plan"`` (the default then) linearizes
every stage at its own point of the plan instead of once at the measured state, and iterates
(:mod:`.iterated`): ``x_i ~ from_flat(Z_lin_i) + S_i Psi_i (V - V_lin)``, the cost and the rows
rebuilt on it, re-solved up to ``linearization_iterations`` times; ``last_iterations`` counts them.
With the u-held prediction re-discretized along the plan (``hold_update_tol``) the step then
iterates on the plant's own samples and their exact Jacobians (:mod:`.plan_sample`), from the
best of the plans by the cost on those samples.

Hot path (linear state maps, the quarter car): steps 1-4 are ONE :class:`FastFunction` call
(generated C, or CasADi's buffer evaluator without a compiler) from (x, dbar, preview) to z, gs,
the unconstrained plan ``V = Dv (-Hs^-1 gs)``, its largest scaled bound violation and
``u = input_map(x, V_0, dbar)``. With no rows and ``scaling`` on, a plan inside the box is the
QP's solution (a convex QP's unconstrained minimizer, when feasible, is its minimizer), so the
backend is called only when it leaves the box; then the same function is called once more
with the solver's v(k) for u. ``n_unconstrained`` / ``n_qp`` count the two paths. Nonlinear
state maps take the general path above (one linearization call, numpy, the backend).

C step (``engine="auto"``, the default, where supported; :mod:`.c_engine`): the whole step of the
two paths above -- flat coordinates, gs (and, for nonlinear state maps, the relinearized Hs),
the box QP with flatmpc's own solver (``solver="boxqp"``, which ``solver="auto"`` chooses for a
box-only QP of at most ``BOXQP_MAX_NU`` variables), the input map and the fallback -- is one C
call: the code ``flatmpc export`` writes, compiled with the controller's matrices as run-time data.
Rows (actuator limits, state constraints) and other backends keep the Python step
(``engine_reason`` says why); ``engine="python"`` always does.

Weighted named quantities (``quantities``): each weighted quantity q(x, u, d) composed with
``x = from_flat(z, dbar)`` and ``u = input_map(x, v, dbar)`` must be affine in (z, v, dbar)
(:func:`flat_quantity_matrices`; otherwise ConfigurationError naming it: no silent
linearization). Stage k = 0 .. Np-1 weighs ``q_k = Cz z_k + Cv v_k + Cd dbar_k + q0`` with z_k the
flat state at t_k (z_0 = z, the measured one), v_k the input held over [t_k, t_k+1) and dbar_k
the disturbance at t_k (``"preview"``: dbar_0 = dbar, dbar_k = preview[k-1]; ``"paper"``: the
Cd term is dropped as the paper drops Dr) -- the samples at which the simulator logs quantities
(x_k, u_k, d_k) and at which NMPC evaluates them. So ``g = F z + G dbar_pred + Gd dbar + g0``.

Constraints (optional, all hard):

* ``state_constraints``: ``lo <= a' x_i <= hi`` for i = 1..Np with a over the states, for
  quantities affine in x (suspension travel ``zs - zu``: ``a = {"zs": 1, "zu": -1}``). They are
  affine in V because x_i is; the disturbance part c_i uses the previewed dbar
  (``"preview"``) or the current dbar held over the horizon (``"paper"``, whose cost ignores it).
* ``u_min``/``u_max``: actuator limits on u(k+i), i = 0..Np-1, with u = input_map(x_i, v_i,
  dbar_i) linearized along the prediction of the shifted previous plan (one mapped
  FastFunction call per step): ``u_i ~ U_i + (Ju_x W_i + Ju_v E_i)(V - V_prev)``.

References (``reference=``, :mod:`flatmpc.references`)
-----------------------------------------------------
With a reference the cost weighs the error to it over the whole horizon: the predicted states'
``x_i - x_ref_i`` (i = 1..Np) and ``v_i - v_ref_i`` (i = 0..Np-1), z_ref read at ``t + i Ts``
and v_ref at ``t + (i + 1/2) Ts``, the middle of v_i's hold interval (a held v then follows a
smooth v_ref to O(Ts^2)); a preview of the reference, not only its value at t. Linear state map:
``x_i - x_ref_i = S (Z_i - Zref_i)`` (the disturbance parts cancel), so the linear term gains
``-(W' Qbar blockdiag(S) Zref + Rbar Vref)``, precomputed as one matrix; the per-step work is
one small matrix-vector product into the step function's ``g0s`` input (none at all for a
constant setpoint, folded in once; none for ``reference=None``). Nonlinear state map:
``x_ref_i = from_flat(z_ref_i, dbar_i)`` (dbar_i the previewed dbar, zero in the paper model, as
the prediction's), one mapped FastFunction call per step (once for a constant setpoint), and the
map is linearized at the reference's state at t = 0 for the constant H and the scaling (then at
the measured x every step). Weighted quantities stay absolute. Before the first plan, the QP is
warm-started from v_ref.

Limits from the scenario (:meth:`flatmpc.scenario.Scenario.resolve_limits`, ``docs/limits.md``):
input limits become ``u_min``/``u_max`` with rows on the first ``input_limit_stages`` stages (default
None: every stage, all hard unless ``input_hard_stages`` makes later ones soft), re-linearized along the new plan while
it moves (``relinearize_iter``, ``relinearize_tol``); state limits and limits on quantities affine
in x become ``soft_constraints``: rows ``lo - s <= a' x_i <= hi + s`` with one slack per row and
stage and the exact penalty ``soft_penalty`` (:class:`~flatmpc.controllers.limits_support.SoftRowsQP`),
so the QP is feasible whatever they say. The applied u is clipped to the input limits after the
input map (a ``"clip"`` event when it acts), so it never leaves them.

If the solver does not report SOLVED (or returns non-finite values), the controller re-solves the
same QP with every row soft (:mod:`.recovery`: the exact penalty, an ``"soft_recovery"`` event
naming the relaxed rows, ``last_status = StepStatus.INACCURATE``); if that fails too it applies
the shifted previous plan for at most 3 steps, then the flat chain's LQR law clipped to the v
bounds (:mod:`.safeguard`), ``last_status = StepStatus.FALLBACK`` and a
:class:`~flatmpc.controllers.base.ControllerEvent` with the solver status, its iterations and the
hard rows the returned point violates. Where the input map is singular or not finite, the
plant's LQR at the operating point replaces it; u is never non-finite (``docs/limits.md``).

Modules
-------
:mod:`.options` (``MPCDFOptions``, ``StateConstraint``), :mod:`.ocp` (``FlatOCP``: the options resolved
against the system, frozen), :mod:`.problem` (``CondensedProblem``, ``build_problem``, ``condense``: what is
computed once, frozen and inspectable), :mod:`.quantities` (``flat_quantity_matrices``), :mod:`.condensing`
(Phi, Psi, H, scaling), :mod:`.rows` (state and actuator rows: ``RowLayout``, ``QPRows``), :mod:`.hot_path`
(the linear-map ``StepFunction`` and its step), :mod:`.nonlinear` (the nonlinear-map step),
:mod:`.nonlinear_compiled` (that step in one compiled call without rows: a frozen ``TermsCall`` built once,
``step_compiled``), :mod:`.monotone_rows` (exact actuator rows of a monotone input map),
:mod:`.state_constraint`, :mod:`.references`, :mod:`.apply` (solve, plan, fallback, applied u),
:mod:`.iterated` (nonlinear state maps linearized along the plan, iterated), :mod:`.hold_expm` (the u-held
chain's exponential, generated), :mod:`.extraction` (the data the generated C step and the export share),
:mod:`.recovery` (the all-soft re-solve), :mod:`.safeguard` (the fallback laws), :mod:`.prediction`
(``RunningPrediction``: the hold in use and the running terms), :mod:`.hessian` (``RunningHessian``),
:mod:`.state` (``StepState``, ``Workspace``), :mod:`.consumers` (what follows the running prediction),
:mod:`.inspection`, :mod:`.controller` (``MPCDFController``: the constructor, reset, ``step`` and the
protocol; every part's state has one owner and every part's behaviour is a module of functions bound as its
methods) and :mod:`.factories` (``make_mpc_df``, ``make_mpc_df_preview``).
"""

from __future__ import annotations

from flatmpc.controllers.mpc_df.controller import MPCDFController
from flatmpc.controllers.mpc_df.factories import make_mpc_df, make_mpc_df_preview
from flatmpc.controllers.mpc_df.options import DisturbanceModel, MPCDFOptions, StateConstraint
from flatmpc.controllers.mpc_df.quantities import flat_quantity_matrices

__all__ = [
    "DisturbanceModel",
    "MPCDFController",
    "MPCDFOptions",
    "StateConstraint",
    "flat_quantity_matrices",
    "make_mpc_df",
    "make_mpc_df_preview",
]
