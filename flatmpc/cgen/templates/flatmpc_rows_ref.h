/* flatmpc_rows_ref: the reference terms of MPC-DF's step with rows for a linear state map (part of flatmpc,
 * MIT; references._setup_reference_terms of the Python step, same terms). With x_i - x_ref_i = S (Z_i - Zref_i)
 * the scaled linear term of the QP gains
 *     g_ref = -(Dv / c) (W' Qbar blockdiag(S) Zref + Rbar Vref)
 *           = -(Dv / c) (sum_i W3_i' Q3_i' S Zref_i + blockdiag(R) Vref),
 * Zref (Np, nx) the reference's z at t + i Ts (i = 1..Np), Vref (Np nu) its v at the hold intervals' middles
 * t + (i + 1/2) Ts, W3 (Np nx, NU) the condensed prediction's x sensitivity (stage i's block has its
 * nonzero columns before (i + 1) nu: x(k+i+1) depends on v_0..v_i), Q3 (Np, nx, nx) the stage weights,
 * S (nx, nx), R (nu, nu), Dv (NU), c the cost scale. Row-major; allocates nothing. */
#ifndef FLATMPC_ROWS_REF_H
#define FLATMPC_ROWS_REF_H

/* g (NU) = g_ref above; y (2 nx) scratch. */
void flatmpc_rows_ref_grad(int nx, int nu, int Np, const double* W3, const double* Q3, const double* S,
                           const double* R, const double* Dv, double cost_scale, const double* Zref,
                           const double* Vref, double* y, double* g);

#endif
