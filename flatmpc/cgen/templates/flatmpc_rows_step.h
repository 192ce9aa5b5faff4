/* flatmpc_rows_step: MPC-DF's step with QP rows for a linear state map, the whole data flow of
 * flatmpc/cgen/rows_qp.py in C (part of flatmpc, MIT): flatmpc_rows_step_step(k) runs steps 1-3 (_begin:
 * the stage starts along the shifted plan, the feedback's Jacobians there, the move test), when the
 * feedback moved step 4 (_recondense: the stage hold re-discretized and the prediction re-condensed,
 * flatmpc_condense.h) and steps 5-9 (_finish: residual, gs, rows, QP, re-linearization, plan, u). No
 * allocation after _new, no callback.
 *
 * Fields (flatmpc_rows_step_field(k, id, &n): a pointer to n doubles, row-major): see the enum in
 * flatmpc_rows_step.c and flatmpc/cgen/rows_step.py (FIELDS). Before a step the caller writes x, dbar and
 * dpred (the preview), and with a reference its terms' data (fields ref, ref_flags; flatmpc_rows_ref.h); after it
 * reads u, u_ok, screen, plan, info (solves, moved, re-condensed,
 * doublings) and, on a failed QP, x_qp, gs, z and the rows (flatmpc_rows_step_rows).
 *
 * Built with FLATMPC_RS_FIXED_HOLD defined (a constant within-sample feedback: a linear plant), the stage hold
 * stays the one written into the fields: _begin computes z, the shifted plan and the drift only and never
 * returns FLATMPC_ROWS_NEED_HOLD, there is no residual (res NULL; flatmpc_residual.c is not part of the unit),
 * tol is not read, and the unit needs no flatmpc_step_holdjac.
 *
 * Built with FLATMPC_RS_STATE_HOLD defined (hold_update_along="state"): one feedback for the horizon, at x and
 * the last applied u (field u_last, written by the caller before each step; 0 before the first), compared with
 * the one in use and, when it moved, discretized once and held at every stage; no residual (res NULL;
 * flatmpc_residual.c is not part of the unit); flatmpc_step_holdjac is (x, u, dbar, p) -> (Jx, Jd). */
#ifndef FLATMPC_ROWS_STEP_H
#define FLATMPC_ROWS_STEP_H

#include "flatmpc_condense.h"
#include "flatmpc_force_qp.h"
#include "flatmpc_residual.h"
#include "flatmpc_rows_ref.h"

#define FLATMPC_ROWS_CONTINUE 0
#define FLATMPC_ROWS_NEED_HOLD 1
#define FLATMPC_ROWS_NONFINITE (-500) /* non-finite flat coordinates or QP data: no QP solved */

typedef struct flatmpc_rows_step flatmpc_rows_step_t;

/* nc: state constraints (rows nr = Np nc); nK: stages with actuator rows; n_more: re-linearized solves
 * after the first; tol: hold_update_tol. force: the rows' QP, res: the residual (NULL without; always NULL
 * with FLATMPC_RS_FIXED_HOLD), cond: the
 * re-discretization and condensing; all three owned from here on (freed also when _new fails). NULL: out
 * of memory. */
flatmpc_rows_step_t* flatmpc_rows_step_new(int nx, int nu, int nb, int n_p, int Np, int nc, int nK, int n_more,
                                           double tol, flatmpc_force_qp_t* force, flatmpc_residual_t* res,
                                           flatmpc_condense_t* cond, const double* p);
double* flatmpc_rows_step_field(flatmpc_rows_step_t* k, int id, int* n);
/* One step on the inputs written (x, dbar, dpred). Returns DAQP's exit flag of the last solve (1, 2
 * solved), or FLATMPC_ROWS_NONFINITE; info as above. */
int flatmpc_rows_step_step(flatmpc_rows_step_t* k);
/* The step's parts (tests): _begin returns FLATMPC_ROWS_NEED_HOLD when the feedback along the plan moved
 * (fields K, Jx, Jd hold it); _recondense re-discretizes at them and re-condenses into the fields (returns
 * 1, or 0 when the hold is not finite: nothing changed); _finish continues with accepted = 1 after a
 * re-condensing. _finish returns as _step, *solves the QP solves. */
int flatmpc_rows_step_begin(flatmpc_rows_step_t* k);
int flatmpc_rows_step_recondense(flatmpc_rows_step_t* k);
int flatmpc_rows_step_finish(flatmpc_rows_step_t* k, int accepted, int* solves);
/* The QP's working set forgotten (a cold start); the QP's current rows copied out (A m*NU, l, u m, the
 * actuator rows' scales nK nu). */
void flatmpc_rows_step_cold(flatmpc_rows_step_t* k);
/* flatmpc_force_qp_unconstrained_first of the step's QP (on = 0: DAQP at every solve; tests) */
void flatmpc_rows_step_unconstrained_first(flatmpc_rows_step_t* k, int on);
long flatmpc_rows_step_unconstrained_solves(const flatmpc_rows_step_t* k);

/* flatmpc_force_qp_keep_rows of the step's QP (on = 0: DAQP's M of every row at every solve; tests) */
void flatmpc_rows_step_keep_rows(flatmpc_rows_step_t* k, int on);
void flatmpc_rows_step_rows(const flatmpc_rows_step_t* k, double* A, double* l, double* u, double* scale);
void flatmpc_rows_step_free(flatmpc_rows_step_t* k);

#endif
