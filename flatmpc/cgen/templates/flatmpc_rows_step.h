/* flatmpc_rows_step: MPC-DF's step with QP rows for a linear state map, steps 1-3 and 5-9 of the data
 * flow in flatmpc/cgen/rows_qp.py, in C (part of flatmpc, MIT). Step 4 (the condensing after a
 * re-discretization) is the caller's: _begin returns FLATMPC_ROWS_NEED_HOLD when the feedback along the
 * plan moved, the caller re-discretizes, re-condenses and writes the new data into the fields, then
 * _finish continues (accepted = 1), or continues with the old prediction (accepted = 0).
 *
 * Fields (flatmpc_rows_step_field(k, id, &n): a pointer to n doubles, row-major): see FLATMPC_ROWS_FIELDS
 * in flatmpc_rows_step.c and flatmpc/cgen/rows_step.py. Every buffer is allocated once by _new. */
#ifndef FLATMPC_ROWS_STEP_H
#define FLATMPC_ROWS_STEP_H

#include "flatmpc_force_qp.h"
#include "flatmpc_residual.h"

#define FLATMPC_ROWS_CONTINUE 0
#define FLATMPC_ROWS_NEED_HOLD 1
#define FLATMPC_ROWS_NONFINITE (-500) /* non-finite flat coordinates or QP data: no QP solved */

typedef struct flatmpc_rows_step flatmpc_rows_step_t;

/* nc: state constraints (rows nr = Np nc); nK: stages with actuator rows; n_more: re-linearized solves
 * after the first; tol: hold_update_tol; residual: 1 when the residual runs every step; has_drift: 1
 * when the prediction carries the disturbance's drift Pd. force: the rows' QP (owned from here on),
 * res: the residual (owned; NULL without). NULL: out of memory. */
flatmpc_rows_step_t* flatmpc_rows_step_new(int nx, int nu, int nb, int n_p, int Np, int nc, int nK, int n_more,
                                           double tol, int has_drift, flatmpc_force_qp_t* force,
                                           flatmpc_residual_t* res, const double* p);
double* flatmpc_rows_step_field(flatmpc_rows_step_t* k, int id, int* n);
int flatmpc_rows_step_begin(flatmpc_rows_step_t* k);
/* Returns DAQP's exit flag of the last solve, or FLATMPC_ROWS_NONFINITE; *solves the QP solves. */
int flatmpc_rows_step_finish(flatmpc_rows_step_t* k, int accepted, int* solves);
/* The QP's working set forgotten (a cold start); the QP's current rows copied out (A m*NU, l, u m, the
 * actuator rows' scales nK nu). */
void flatmpc_rows_step_cold(flatmpc_rows_step_t* k);
void flatmpc_rows_step_rows(const flatmpc_rows_step_t* k, double* A, double* l, double* u, double* scale);
void flatmpc_rows_step_free(flatmpc_rows_step_t* k);

#endif
