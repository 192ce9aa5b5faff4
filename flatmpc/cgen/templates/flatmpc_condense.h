/* flatmpc_condense: the u-held chain re-discretized per stage and MPC-DF's prediction re-condensed, step 4
 * of the step with rows (flatmpc/cgen/rows_qp.py; hold_expm.HoldExponential.discretize, prediction._condense
 * and rows._build_state_rows of the Python step, same terms). Part of flatmpc, MIT.
 *
 * Hold (one stage, M = A + B K_i, X = M Ts): the top rows of expm(G Ts) of hold.hold_generator are
 *     Ad = I + Ts phi1(X) A,  Bd = Ts phi1(X) B,  E1 = Ts phi2(X) B Kd_i,  E2 = 2 Ts phi3(X) B Kd_i,
 * phi_k(X) = sum_j X^j / (j + k)!; computed on the balanced D^-1 X D (d: powers of two, exact), scaled by
 * 2^-s until its 1-norm is <= 1 (s chosen per stage from that norm: no fixed number of squarings), a
 * Taylor polynomial of degree 16 for phi3 (Horner; phi2, phi1, phi0 by phi_k = X phi_(k+1) + I / k!),
 * then s doublings phi_k(2X) = 2^-k (phi0 phi_k + sum_{j=1..k} phi_j / (k - j)!).
 *
 * Condensing (stage matrices Ad_i, Bd_i, E1_i, E2_i): Phi, Psi of z(k+i+1) = Ad_i z(k+i) + Bd_i v(k+i),
 * W3_i = S Psi_i, the cost H = sum_i W3_i' Q3_i W3_i + Rbar (+ the quantities q_k = Cz z_k + Cv v_k + Cd dbar_k + q0 weighted
 * by Wq), F, G, Gd, g0, the residual's gradient Gr, scaled by Dv and 1 / cost_scale (Hs, Fs, Gs, Gds,
 * g0s, Gr; the drift's terms included: stage i adds E1_i a1_i + E2_i a2_i, a = W [dbar_0 .. dbar_Np]), and
 * the state rows a_c' x_i: Astate (scaled by Dv and the fixed row scale rs) and Kz. The drift itself
 * (hold.drift_prediction's Pd [dbar_0 .. dbar_Np]) by its recursion per step: _drift.
 * Shapes (row-major): Phi (Np nx, nx), Psi and W3 (Np nx, NU), Hs (NU, NU),
 * Fs (NU, nx), Gs (NU, Np nb), Gds (NU, nb), g0s (NU), Gr (NU, Np nx), Kz (Np nc, nx), Astate (Np nc, NU);
 * the stage matrices stacked: Ad (Np, nx, nx), Bd (Np, nx, nu), E1, E2 (Np, nx, nb), K (Np, nu, nx),
 * Kd (Np, nu, nb). Every buffer is allocated by _new; _hold and _run allocate nothing. */
#ifndef FLATMPC_CONDENSE_H
#define FLATMPC_CONDENSE_H

typedef struct flatmpc_condense flatmpc_condense_t;

/* Sizes (nq quantities, nc state constraints; preview: 1 when the disturbance is previewed, the drift
 * and the Cd terms then enter); the chain A (nx*nx), B (nx*nu), the balancing d (nx), Ts [s]; S (nx*nx),
 * Dr (nx*nb), the stage weights Q3 (Np*nx*nx), R (nu*nu), Cz (nq*nx), Cv (nq*nu), Cd (nq*nb), q0 (nq),
 * Wq (nq*nq), the drift windows W1, W2 (Np*(Np+1)), Dv (NU), cost_scale, the constraints a (nc*nx) and
 * the rows' scale rs (Np*nc), the cost's state offset xc (nx: x = S z + Dr dbar + xc in x' Q x, a linear state
 * map's constant offset; zeros for none). NULL: out of memory. */
flatmpc_condense_t* flatmpc_condense_new(int nx, int nu, int nb, int Np, int nq, int nc, int preview,
                                         const double* A, const double* B, const double* d, double Ts,
                                         const double* S, const double* Dr, const double* Q3, const double* R,
                                         const double* Cz, const double* Cv, const double* Cd, const double* q0,
                                         const double* Wq, const double* W1, const double* W2, const double* Dv,
                                         double cost_scale, const double* a, const double* rs,
                                         const double* xc);

/* The stage hold for K, Kd (header comment). Returns 1 when Ad and Bd are finite (0: the outputs are not
 * to be used); *squarings: the largest stage's doublings. */
int flatmpc_condense_hold(flatmpc_condense_t* k, const double* K, const double* Kd, double* Ad, double* Bd,
                          double* E1, double* E2, int* squarings);
/* The same for one feedback over the horizon: stage 0's K, Kd (the first nu nx, nu nb entries read) discretized
 * once and its hold written into every stage. */
int flatmpc_condense_hold_once(flatmpc_condense_t* k, const double* K, const double* Kd, double* Ad, double* Bd,
                               double* E1, double* E2, int* squarings);

/* The condensed prediction from the stage hold (header comment). Returns 1 when it carries the drift
 * (preview, nb > 0 and some E entry nonzero; else the drift enters nothing). */
int flatmpc_condense_run(flatmpc_condense_t* k, const double* Ad, const double* Bd, const double* E1,
                         const double* E2, double* Phi, double* Psi, double* W3, double* Hs, double* Fs,
                         double* Gs, double* Gds, double* g0s, double* Gr, double* Kz, double* Astate);

/* _run on the last _hold's own outputs (Ad, Bd, E1, E2 as it wrote them), the drift's cost terms through
 * its factors E_i = T_i Kd_i (rank nu; the same result to rounding); as _run when no finite _hold came before. */
int flatmpc_condense_run_held(flatmpc_condense_t* k, const double* Ad, const double* Bd, const double* E1,
                              const double* E2, double* Phi, double* Psi, double* W3, double* Hs, double* Fs,
                              double* Gs, double* Gds, double* g0s, double* Gr, double* Kz, double* Astate);

/* The drift Zd (Np*nx) of z(k+1..k+Np) for dbar over the horizon Dall ((Np+1)*nb, the current one first):
 * Zd_0 = c_0, Zd_i = Ad_i Zd_(i-1) + c_i, c_i = E1_i a1_i + E2_i a2_i (= Pd Dall of hold.drift_prediction). */
void flatmpc_condense_drift(const flatmpc_condense_t* k, const double* Ad, const double* E1, const double* E2,
                            const double* Dall, double* Zd);

void flatmpc_condense_free(flatmpc_condense_t* k);

#endif
