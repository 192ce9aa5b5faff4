/* flatmpc_residual: the one-sample model's residual along the plan, step 5 of MPC-DF's step with rows
 * (flatmpc/cgen/rows_qp.py; RunningPrediction.apply_residual of the Python step). Part of flatmpc, MIT.
 *
 * For the stage starts X (Np x nx), the inputs U (Np x nu) and plan V (Np x nu) along it and dbar over
 * the horizon Dall ((Np + 1) x nb, the current one first), the plant's sample from every stage
 * (the generated flatmpc_res_sample: RK4 with u held, d the Hermite polynomial of the previewed d and
 * its derivatives, or the quadratic through three previewed samples) gives x(k+i+1); in flat
 * coordinates z = M x + N dbar + z0 its difference from the stage's u-held model
 *     r_i = z(x_{i+1}) - (Ad_i zbar_i + Bd_i v_i + E1_i a1_i + E2_i a2_i),   a1, a2 = W1 Dall, W2 Dall,
 * propagated Zr_0 = r_0, Zr_i = Ad_i Zr_{i-1} + r_i, and its gradient g = Gr Zr (NU). All arrays
 * row-major; the stage matrices stacked (Np of each). Memory: allocated once by _new. */
#ifndef FLATMPC_RESIDUAL_H
#define FLATMPC_RESIDUAL_H

typedef struct flatmpc_residual flatmpc_residual_t;

/* hermite_orders: 0 (the quadratic) or K = 2, 3 (orders of d in dbar used at both ends); M (nx*nx),
 * N (nx*nb), z0 (nx), W1, W2 (Np*(Np+1)), p (n_p); Ts [s]. NULL: out of memory. */
flatmpc_residual_t* flatmpc_residual_new(int nx, int nu, int nb, int nd, int n_p, int Np, int hermite_orders,
                                         double Ts, const double* M, const double* N, const double* z0,
                                         const double* W1, const double* W2, const double* p);

/* Records the nonzero columns of each row of Gr (NU*Np*nx, row-major): flatmpc_residual_eval sums those alone.
 * Call it whenever Gr's zero pattern may have changed; until the first call every column is summed. */
void flatmpc_residual_ranges(flatmpc_residual_t* k, const double* Gr);

/* Zr (Np*nx) and g (NU) for one step; Ad (Np*nx*nx), Bd (Np*nx*nu), E1, E2 (Np*nx*nb) the stage hold
 * and Gr (NU*Np*nx) the gradient of the condensed cost (both move with a re-discretization). Returns 1,
 * or 0 when r is not finite or Dall holds a non-finite entry (Zr and g untouched). */
int flatmpc_residual_eval(flatmpc_residual_t* k, const double* X, const double* U, const double* V,
                          const double* Dall, const double* Ad, const double* Bd, const double* E1,
                          const double* E2, const double* Gr, double* Zr, double* g);

void flatmpc_residual_free(flatmpc_residual_t* k);

#endif
