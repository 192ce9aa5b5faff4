/* flatmpc_nl_step: MPC-DF's step with QP rows for a NONLINEAR state map, in C (part of flatmpc, MIT).
 *
 * The Python reference is flatmpc/controllers/mpc_df/iterated.py (iterate: the chain's iterations
 * linearized along the plan, then the iterations on the plant's own samples with the merit's
 * backtracking), with the rows of rows.py and the condensed cost of nonlinear.py; this file does
 * the same linear algebra in the same order. The data flow of one step:
 *
 *   z, S, Dr       the state map's linearization at the measured x (generated flatmpc_nl_lin, S = Jx^-1)
 *   V_lin          the shifted plan (v_ref, zeros before the first plan)
 *   warm           a plan the samples' iterations converged to on the step before: the samples' iterations
 *                  from the shifted plan (or the law plan) only; where they fail, the cold step below
 *   chain          Z = Phi z + Psi V_lin, (X, S_i, Dr_i) = from_flat along Z (flatmpc_nl_planlin); the flat
 *                  chain's LQR law plan where that plan has no state; the feedback K_i = dv/dx_i S_i along
 *                  the plan (flatmpc_nl_holdjac): moved by more than the tolerance, the chain
 *                  re-discretized per stage (flatmpc_nl_hexp, the generated exponentials) and re-condensed;
 *                  beyond the generated squarings the exponentials again at Ts / 2^j, squared j times here
 *   iterations     W3 = S_i Psi_i, the condensed cost (gs, Hs), the state rows, the actuator rows and the
 *                  QP (flatmpc_force_qp_first), until the plan settles or the budget ends
 *   samples        the start with the lowest merit among the shifted plan, the chain's plan and the law
 *                  plan; iterations on the plant's samples (flatmpc_nl_sample: X and dX/dV) with each QP
 *                  step backtracked on the merit (cost on the samples + every row's excess at the exact
 *                  penalty; flatmpc_rows_alpha for the inputs)
 *   output         plan = Dv x_qp, u = input map at (x, v_0) with its decoupling screen (flatmpc_nl_umap)
 *
 * Fields (flatmpc_nl_step_field(k, id, &n): n doubles, row-major): FLATMPC_NL_FIELDS in the .c and
 * flatmpc/cgen/nonlinear_step.py. Every buffer is allocated once by _new; a step allocates nothing. */
#ifndef FLATMPC_NL_STEP_H
#define FLATMPC_NL_STEP_H

#include "flatmpc_force_qp.h"

#define FLATMPC_NL_DONE 0
#define FLATMPC_NL_NONFINITE (-500) /* non-finite flat coordinates or QP data: no QP result */

typedef struct flatmpc_nl_step flatmpc_nl_step_t;

/* nc: state constraints (nr = Np nc rows); nK: stages with actuator rows; ns, soft: the QP's soft rows
 * (indices into the nr + nK nu rows); L: linearization_iterations; lin_tol, hold_tol: the iterations' and
 * the feedback's tolerances; opts bits: 1 the feedback along the plan (holdjac), 2 the plant's samples,
 * 4 a reference, 8 a flat LQR law, 16 the preview model, 32 soft state rows (their penalty follows the rows'
 * scale), 64 the chain's iterations on every step (no warm start from the samples' plan). n_hexp: the hold
 * exponential's size. force: the rows' QP (owned from here on, freed also when _new fails). NULL: out of
 * memory. */
flatmpc_nl_step_t* flatmpc_nl_step_new(int nx, int nu, int nb, int n_p, int Np, int nc, int nK, int ns,
                                       const int* soft, int L, double lin_tol, double hold_tol, double cost_scale,
                                       double l1, double l2, int opts, int n_hexp, flatmpc_force_qp_t* force);
double* flatmpc_nl_step_field(flatmpc_nl_step_t* k, int id, int* n);
/* One step (the status field: the result's flag, the QP solves, FLATMPC_NL_DONE, the re-discretizations,
 * those beyond the generated squarings); returns FLATMPC_NL_DONE. */
int flatmpc_nl_step_begin(flatmpc_nl_step_t* k);
void flatmpc_nl_step_cold(flatmpc_nl_step_t* k);
/* The last QP's rows copied out: A (m*NU), l, u (m), the actuator rows' scales (nK nu). */
void flatmpc_nl_step_rows(const flatmpc_nl_step_t* k, double* A, double* l, double* u, double* scale);
void flatmpc_nl_step_free(flatmpc_nl_step_t* k);

#endif
