/* flatmpc_softqp: MPC-DF's QP with soft rows, solved by DAQP's own soft constraints (part of flatmpc, MIT).
 *
 *     minimize 0.5 x' H x + g' x + sum_i (q_i s_i + 0.5 h_i s_i^2)
 *     subject to lb <= x <= ub,
 *                l_i - s_i <= A_i x <= u_i + s_i, s_i >= 0   (soft rows i)
 *                l_j <= A_j x <= u_j                         (hard rows j)
 *
 * The QP of flatmpc.controllers.limits_support.SoftRowsQP, posed as DAQP's soft constraints (no slack
 * variables): the soft rows are marked DAQP_SOFT with the weights w = q and rho = 1 / h on both
 * sides, DAQP's penalty w s + s^2 / (2 rho) per violated side; the box of x is DAQP's simple bounds;
 * infinite bounds are passed as +-1e30. The caller owns every buffer of flatmpc_softqp_t (sizes
 * below); flatmpc_softqp_setup allocates DAQP's workspace once, flatmpc_softqp_solve allocates nothing
 * and starts from the last working set. A is row-major (m x n).
 */
#ifndef FLATMPC_SOFTQP_H
#define FLATMPC_SOFTQP_H

#include "flatmpc_daqp.h"

#define FLATMPC_SOFTQP_NO_WEIGHTS (-101) /* setup: DAQP built without individual soft weights */

typedef struct {
  int n, m, ns;          /* variables, rows, soft rows */
  const int* soft;       /* ns: indices of the soft rows */
  double* H;             /* n*n */
  double* f;             /* n */
  double* A;             /* m*n, row-major */
  double* bupper;        /* n + m: [ub; u] */
  double* blower;        /* n + m: [lb; l] */
  int* sense;            /* n + m */
  double* w;             /* n + m: linear soft weights (0 on hard constraints) */
  double* rho;           /* n + m: reciprocal quadratic soft weights (0 on hard constraints) */
  double* lam;           /* n + m: DAQP's multipliers */
  double primal_tol;
  int iter_limit;
  int rows_kept;         /* 1: DAQP's M was last formed with its normalized Rinv (flatmpc_softqp_solve_rows) */
  int keep_rows;         /* 0: flatmpc_softqp_solve_rows forms all of M (the comparison of tests); bind sets 1 */
  flatmpc_daqp_t daqp;
} flatmpc_softqp_t;

/* Fills the fields (for a caller that cannot write the struct itself: ctypes). */
void flatmpc_softqp_bind(flatmpc_softqp_t* s, int n, int m, int ns, const int* soft, double* H, double* f,
                         double* A, double* bupper, double* blower, int* sense, double* w, double* rho,
                         double* lam, double primal_tol, int iter_limit);

/* DAQP's setup on the data in the buffers (H, f, A, bounds), every constraint inactive, then the
 * weights q, h (ns). Returns DAQP's setup flag (< 0: failed), FLATMPC_SOFTQP_NO_WEIGHTS when the
 * weights were refused. */
int flatmpc_softqp_setup(flatmpc_softqp_t* s, const double* q, const double* h);

/* New penalty weights q, h (ns), in effect from the next solve. Returns 1, or 0 when refused. */
int flatmpc_softqp_penalty(flatmpc_softqp_t* s, const double* q, const double* h);

/* One solve after the buffers named by mask (DAQP_UPDATE_*) changed. x (n): the solution; *iter
 * DAQP's iterations. Returns DAQP's exit flag (1 optimal, 2 optimal with a soft row relaxed, < 0 failure). */
int flatmpc_softqp_solve(flatmpc_softqp_t* s, int mask, double* x, int* iter);

/* flatmpc_softqp_solve after new rows row0.. of A and the data in mask (M, d and v are formed whatever the
 * mask), M formed here with DAQP's sums in DAQP's order (the same solve, bit for bit), DAQP's sums started at
 * each block of rows' last nonzero column (the rest exact zeros): for rows row0.. only when the rows before
 * them and H are unchanged since the last solve and the last update formed M with the normalized factor of H
 * (not the first solve after a new H: DAQP forms M there before it normalizes the factor, and again, rounded
 * differently, after), else for all rows. DAQP's own update of all of M (flatmpc_softqp_solve(s, mask |
 * DAQP_UPDATE_M | DAQP_UPDATE_d | DAQP_UPDATE_v, x, iter)) when the mask has DAQP_UPDATE_Rinv or
 * DAQP_UPDATE_sense, keep_rows is 0, or the workspace is one this does not cover (flatmpc_softqp.c). */
int flatmpc_softqp_solve_rows(flatmpc_softqp_t* s, int mask, int row0, double* x, int* iter);

/* DAQP's workspace released (the caller's buffers stay). */
void flatmpc_softqp_free(flatmpc_softqp_t* s);

#endif
