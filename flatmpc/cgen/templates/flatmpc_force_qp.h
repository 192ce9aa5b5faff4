/* flatmpc_force_qp: MPC-DF's actuator rows along a plan, the QP and the re-linearization loop (part of flatmpc, MIT).
 *
 * Steps 7 (actuator rows) and 8 (QP, re-linearization) of the step's data flow
 * (flatmpc/cgen/rows_qp.py), for given state rows. With x_i = Xfree_i + W3_i V (i = 1..Np, the
 * prediction's free part and its sensitivity to the plan V, NU = Np nu) and the stage starts
 * X = [x, x_1 .. x_{Np-1}], the input map is linearized along a plan Vlin by the generated function
 * flatmpc_rows_alpha(X, Vlin, D, p) -> U, Jx, Jv (stages as columns); actuator row (i, a) is
 *     r = Jx_i W3_{i-1} (i >= 1) + Jv_i on stage i's columns,   u_min - base <= r V <= u_max - base,
 * base = U_i - r Vlin, scaled by Dv (the decision scaling) and divided by its row scale (the given
 * soft rows' fixed scale, else the row's largest entry). The QP (flatmpc_softqp) takes the state rows
 * first, then these; re-linearization: while the new plan Dv x moved from Vlin by more than
 * tol * (max |V| + 1e-12), the rows are rebuilt along it and the QP solved again, except when no
 * actuator row is active at the solution (each one's multiplier zero, the row inside its bounds by
 * more than the primal tolerance) and the inputs along the new plan are within their limits (a row
 * linearized along a plan takes the input map's value there, so the rebuilt rows hold at the solution):
 * only these rows change, so the solution with its multipliers satisfies the new QP's KKT conditions
 * and the re-solve would return it (rows._rows_inactive of the Python step); the loop ends there,
 * without rebuilding the rows.
 * The state rows change only with a new prediction (a new Astate, compared with the last one): a solve after
 * new actuator rows alone forms DAQP's M for those rows only (flatmpc_softqp_solve_rows).
 * Every buffer is allocated once by flatmpc_force_qp_new; the solves allocate nothing.
 */
#ifndef FLATMPC_FORCE_QP_H
#define FLATMPC_FORCE_QP_H

#include "flatmpc_softqp.h"

typedef struct flatmpc_force_qp flatmpc_force_qp_t;

/* Sizes; the QP's constructed data (H NU*NU row-major, g, lb, ub (NU), A (m*NU), l, u (m), m = nr + nK nu),
 * its soft rows (ns indices) and penalty q, h; the input limits umin, umax (nu); Dv (NU); fscale (nK nu, or
 * NULL: each row's largest entry); p (n_p); relin_tol. Returns NULL when DAQP's setup fails or memory runs out. */
flatmpc_force_qp_t* flatmpc_force_qp_new(int nx, int nu, int nb, int n_p, int Np, int nK, int nr, int ns,
                                         const int* soft, const double* q, const double* h, const double* H,
                                         const double* g, const double* lb, const double* ub, const double* A,
                                         const double* l, const double* u, const double* umin,
                                         const double* umax, const double* Dv, const double* fscale,
                                         const double* p, double relin_tol, double primal_tol, int iter_limit);

/* The first solve: rows along Vlin (NU) for the stage start x (nx), Xfree (Np*nx, row-major: x_i's free
 * part), W3 (Np*nx*NU, row-major (i, x, n); read in place, also by flatmpc_force_qp_relinearize: keep it
 * unchanged until that returns; causal: the entries of row block i from column (i + 1) nu on are zeros, and
 * are not read), D (Np*nb: dbar at the stage starts); gs (NU); H (NU*NU;
 * NULL: unchanged); Astate (nr*NU; NULL: unchanged), lstate, ustate (nr). x_qp (NU): the solution
 * (scaled variables). Returns DAQP's exit flag (-200: a non-finite solution). */
int flatmpc_force_qp_first(flatmpc_force_qp_t* k, const double* x, const double* Xfree, const double* W3,
                           const double* D, const double* Vlin, const double* gs, const double* H,
                           const double* Astate, const double* lstate, const double* ustate, double* x_qp);

/* Up to n_more re-linearized solves after a solve that returned flag (the loop above, stopping at a
 * failed solve); returns the last exit flag and writes the number of solves it made into *solves. */
int flatmpc_force_qp_relinearize(flatmpc_force_qp_t* k, int flag, int n_more, double* x_qp, int* solves);

/* on = 0: re-solve even when the re-solve's point is known (the comparison of tests); 1 (default): skip. */
void flatmpc_force_qp_exact_skip(flatmpc_force_qp_t* k, int on);

/* on = 1: a solve whose unconstrained minimizer -H^-1 g is inside every bound (the simple bounds and all rows) by
 * more than the primal tolerance returns it with zero multipliers and exit flag 1, without a DAQP call (the QP's
 * unique solution: no constraint is active), where H is well conditioned (its Cholesky pivots' squared ratio at most
 * 1e8). 0 (default): every solve by DAQP. The step with rows of a linear state map turns it on (its H is constant
 * between re-condensings); the nonlinear-map step leaves it off: its H, rebuilt at every iteration, loses its rank
 * beside a singular point of the input map (measured: cond 1e10-1e18 on a propeller carriage leaving n = 0), where
 * DAQP's answer and the minimizer's differ by far more than rounding. */
void flatmpc_force_qp_unconstrained_first(flatmpc_force_qp_t* k, int on);

/* The solves decided so (without DAQP) since the construction. */
long flatmpc_force_qp_unconstrained_solves(const flatmpc_force_qp_t* k);

/* on = 0: DAQP's M formed for every row at every solve (the comparison of tests); 1 (default): a solve after
 * new actuator rows only forms their part (flatmpc_softqp_solve_rows, the same solve bit for bit). */
void flatmpc_force_qp_keep_rows(flatmpc_force_qp_t* k, int on);

/* The QP's current rows, copied out: A (m*NU, row-major), l, u (m), and the actuator rows' scales
 * (nK nu; NULL: not copied), each actuator row in the QP being its u-unit row / scale. */
void flatmpc_force_qp_rows(const flatmpc_force_qp_t* k, double* A, double* l, double* u, double* scale);

/* The last solve's row multipliers y (m: the state rows, then the actuator rows; DAQP's, of the scaled rows) and
 * the actuator rows' scales (nK nu; NULL: not copied). */
void flatmpc_force_qp_multipliers(const flatmpc_force_qp_t* k, double* y, double* scale);

/* New soft penalty (ns) for the next solve; forget the working set (cold start); release. */
void flatmpc_force_qp_penalty(flatmpc_force_qp_t* k, const double* q, const double* h);
void flatmpc_force_qp_cold(flatmpc_force_qp_t* k);
void flatmpc_force_qp_free(flatmpc_force_qp_t* k);

/* The maps' verified box lo, hi (nx each, copied; once, at setup): where the input map or its Jacobians are not
 * finite at the stages' predicted states, they are evaluated again at the states clipped to it
 * (rows._input_linearization). Without a call: no box. Returns 0 when memory ran out. */
int flatmpc_force_qp_box(flatmpc_force_qp_t* k, const double* lo, const double* hi);

#endif
