/* flatmpc_rows_step: see flatmpc_rows_step.h. Mirrors RunningPrediction.update_along_plan, stage_feedback
 * (its re-discretization and re-condensing through flatmpc_condense), _moved, hot_path.step,
 * rows._state_rows, rows._force_rows, rows._relinearize and apply._apply of the Python step for a
 * linear state map (same terms, same order of the steps).
 *
 * FLATMPC_RS_FIXED_HOLD (defined before this file in the unit): the within-sample feedback is constant (a
 * linear plant), the stage hold stays the constructed one: no feedback along the plan, no re-discretization,
 * no residual (the Python step's hot_path.step without _update_hold). The unit then holds neither
 * flatmpc_step_holdjac nor flatmpc_residual.c.
 *
 * FLATMPC_RS_STATE_HOLD: hold_update_along="state" (RunningPrediction.update_at_state): one feedback for the
 * horizon, K = Jx S at x and the last applied u (field u_last), re-discretized once and held at every stage
 * when it moved; no residual. flatmpc_step_holdjac is then the feedback's Jacobians at one point,
 * (x, u, dbar, p) -> (Jx, Jd), and flatmpc_residual.c is not part of the unit. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "flatmpc_clock.h"
#include "flatmpc_rows_step.h"

/* GCC: this file at -O2 with its loops vectorized, whatever the flags of the library it is part of (a large one
 * is built at -O1 for its generated functions); the rest of the translation unit keeps its flags */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("O2", "tree-loop-vectorize")
#endif

/* FLATMPC_CD_NX, _NU, _NB (the condensing's, defined before it in the unit, optional): the sizes known when
 * compiling, the step's small loops unrolled; without them the same code with the sizes at run time */
#ifdef FLATMPC_CD_NX
#define RS_NX(k) FLATMPC_CD_NX
#else
#define RS_NX(k) ((k)->nx)
#endif
#ifdef FLATMPC_CD_NU
#define RS_NU(k) FLATMPC_CD_NU
#else
#define RS_NU(k) ((k)->nu)
#endif
#ifdef FLATMPC_CD_NB
#define RS_NB(k) FLATMPC_CD_NB
#else
#define RS_NB(k) ((k)->nb)
#endif

#define rs_now flatmpc_now /* wall time [s] for the per-phase profile (flatmpc_clock.h) */

#if defined(FLATMPC_RS_FIXED_HOLD) || defined(FLATMPC_RS_STATE_HOLD)
#define RS_NO_RESIDUAL 1 /* the unit holds no flatmpc_residual.c */
#endif

#ifndef FLATMPC_RS_FIXED_HOLD
int flatmpc_step_holdjac(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_step_holdjac_work(int* sz_arg, int* sz_res, int* sz_iw, int* sz_w);
#endif
int flatmpc_step_umap(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_step_umap_work(int* sz_arg, int* sz_res, int* sz_iw, int* sz_w);

enum {
  F_M, F_N, F_Z0, F_S, F_DR, F_PHI, F_PSI, F_FS, F_GS, F_GDS, F_G0S, F_GR, F_W3, F_KZ, F_KD, F_A, F_LO, F_HI,
  F_RS, F_AST, F_AD, F_BD, F_E1, F_E2, F_HOLDK, F_HS, F_PLAN, F_ZR, F_GRES, F_KC, F_JX, F_JD, F_U, F_X, F_DBAR,
  F_DPRED, F_FLAGS, F_XQP, F_GSOUT, F_Z, F_DV, F_SCREEN, F_ULO, F_UHI, F_UOK, F_PROF, F_INFO, F_REF, F_REFF,
  F_GREF, F_Q3, F_R, F_CSCALE, F_ULAST, N_FIELDS
};
/* FLAGS: have_plan, Zr_valid, H_pending, has_drift; INFO (the last step): QP solves, 1 when the feedback
 * along the plan moved, 1 when it was re-discretized and re-condensed, the largest stage's doublings of
 * the exponential (see flatmpc_condense.h). The reference (flatmpc_rows_ref.h): REF = [Zref (Np nx); Vref (NU)]
 * written by the caller, REFF = (on, moved: the caller sets it when REF changed, the step clears it), GREF the
 * reference terms of gs (computed when moved or re-condensed), Q3, R, CSCALE the cost's constants they need.
 * ULAST: the last applied u (0 before any step), written by the caller (read with FLATMPC_RS_STATE_HOLD). */

struct flatmpc_rows_step {
  int nx, nu, nb, Np, NU, nc, nr, nK, n_more, n_p;
  double tol;
  double* f[N_FIELDS];
  int n[N_FIELDS];
  double *p, *Vp, *Zm, *X, *Dall, *D, *drift, *pdd, *Xfree, *lst, *ust, *dd, *ref, *Ustage, *Jxc, *Jdc;
  double *Kd, *Adn, *Bdn, *E1n, *E2n, *ry; /* the re-discretization's feedback and stage hold before acceptance */
  double* pz; /* Phi_i z of one stage (nx) */
  const double** arg;
  double** res;
  int* iw;
  double* w;
  flatmpc_force_qp_t* force;
  flatmpc_residual_t* resid;
  flatmpc_condense_t* cond;
};

void flatmpc_rows_step_free(flatmpc_rows_step_t* k) {
  int i;
  if (!k) return;
  for (i = 0; i < N_FIELDS; i++) free(k->f[i]);
  free(k->p); free(k->Vp); free(k->Zm); free(k->X); free(k->Dall); free(k->D); free(k->drift); free(k->pdd); free(k->Xfree);
  free(k->lst); free(k->ust); free(k->dd); free(k->ref); free(k->Ustage); free(k->Jxc); free(k->Jdc);
  free(k->Kd); free(k->ry); free(k->pz); free(k->Adn); free(k->Bdn); free(k->E1n); free(k->E2n);
  free(k->arg); free(k->res); free(k->iw); free(k->w);
  flatmpc_force_qp_free(k->force);
#ifndef RS_NO_RESIDUAL
  flatmpc_residual_free(k->resid);
#endif
  flatmpc_condense_free(k->cond);
  free(k);
}

void flatmpc_rows_step_cold(flatmpc_rows_step_t* k) { flatmpc_force_qp_cold(k->force); }

void flatmpc_rows_step_keep_rows(flatmpc_rows_step_t* k, int on) { flatmpc_force_qp_keep_rows(k->force, on); }

void flatmpc_rows_step_unconstrained_first(flatmpc_rows_step_t* k, int on) {
  flatmpc_force_qp_unconstrained_first(k->force, on);
}

long flatmpc_rows_step_unconstrained_solves(const flatmpc_rows_step_t* k) {
  return flatmpc_force_qp_unconstrained_solves(k->force);
}

void flatmpc_rows_step_rows(const flatmpc_rows_step_t* k, double* A, double* l, double* u, double* scale) {
  flatmpc_force_qp_rows(k->force, A, l, u, scale);
}

static double* rs_alloc(long n, int* ok) {
  double* d = calloc(n > 0 ? n : 1, sizeof(double));
  if (!d) *ok = 0;
  return d;
}

flatmpc_rows_step_t* flatmpc_rows_step_new(int nx, int nu, int nb, int n_p, int Np, int nc, int nK, int n_more,
                                           double tol, flatmpc_force_qp_t* force, flatmpc_residual_t* res,
                                           flatmpc_condense_t* cond, const double* p) {
  int ok = 1, i, sa, sr, si, sw, sa2, sr2, si2, sw2, NU = Np * nu, nr = Np * nc;
  long sizes[N_FIELDS];
  flatmpc_rows_step_t* k = calloc(1, sizeof(flatmpc_rows_step_t));
  if (!k) {
    flatmpc_force_qp_free(force);
#ifndef RS_NO_RESIDUAL
    flatmpc_residual_free(res);
#endif
    flatmpc_condense_free(cond);
    return NULL;
  }
  k->nx = nx; k->nu = nu; k->nb = nb; k->Np = Np; k->NU = NU; k->nc = nc; k->nr = nr; k->nK = nK;
  k->n_more = n_more; k->tol = tol; k->n_p = n_p; k->force = force; k->resid = res;
  k->cond = cond;
  if (force) flatmpc_force_qp_unconstrained_first(force, 1); /* a QP with no active constraint: without DAQP */
  sizes[F_M] = nx * nx; sizes[F_N] = nx * nb; sizes[F_Z0] = nx; sizes[F_S] = nx * nx; sizes[F_DR] = nx * nb;
  sizes[F_PHI] = (long)Np * nx * nx; sizes[F_PSI] = (long)Np * nx * NU;
  sizes[F_FS] = (long)NU * nx; sizes[F_GS] = (long)NU * Np * nb; sizes[F_GDS] = (long)NU * nb; sizes[F_G0S] = NU;
  sizes[F_GR] = (long)NU * Np * nx; sizes[F_W3] = (long)Np * nx * NU; sizes[F_KZ] = (long)nr * nx;
  sizes[F_KD] = (long)nc * nb; sizes[F_A] = (long)nc * nx; sizes[F_LO] = nr; sizes[F_HI] = nr; sizes[F_RS] = nr;
  sizes[F_AST] = (long)nr * NU; sizes[F_AD] = (long)Np * nx * nx; sizes[F_BD] = (long)Np * nx * nu;
  sizes[F_E1] = (long)Np * nx * nb; sizes[F_E2] = (long)Np * nx * nb; sizes[F_HOLDK] = (long)Np * nu * nx;
  sizes[F_HS] = (long)NU * NU; sizes[F_PLAN] = NU; sizes[F_ZR] = (long)Np * nx; sizes[F_GRES] = NU;
  sizes[F_KC] = (long)Np * nu * nx; sizes[F_JX] = (long)Np * nu * nx; sizes[F_JD] = (long)Np * nu * nb;
  sizes[F_U] = nu; sizes[F_X] = nx; sizes[F_DBAR] = nb; sizes[F_DPRED] = (long)Np * nb; sizes[F_FLAGS] = 4;
  sizes[F_XQP] = NU; sizes[F_GSOUT] = NU; sizes[F_Z] = nx; sizes[F_DV] = NU; sizes[F_SCREEN] = 1;
  sizes[F_ULO] = nu; sizes[F_UHI] = nu; sizes[F_UOK] = 1; sizes[F_PROF] = 7;
  sizes[F_INFO] = 4; sizes[F_REF] = (long)Np * nx + NU; sizes[F_REFF] = 2; sizes[F_GREF] = NU;
  sizes[F_Q3] = (long)Np * nx * nx; sizes[F_R] = (long)nu * nu; sizes[F_CSCALE] = 1; sizes[F_ULAST] = nu;
  for (i = 0; i < N_FIELDS; i++) {
    k->f[i] = rs_alloc(sizes[i], &ok);
    k->n[i] = (int)sizes[i];
  }
#ifdef FLATMPC_RS_FIXED_HOLD
  sa = sr = si = sw = 0; /* no feedback along the plan: the input map's work alone */
#else
  flatmpc_step_holdjac_work(&sa, &sr, &si, &sw);
#endif
  flatmpc_step_umap_work(&sa2, &sr2, &si2, &sw2);
  if (sa2 > sa) sa = sa2;
  if (sr2 > sr) sr = sr2;
  if (si2 > si) si = si2;
  if (sw2 > sw) sw = sw2;
  k->p = rs_alloc(n_p, &ok);
  if (ok && n_p) memcpy(k->p, p, sizeof(double) * n_p);
  k->Vp = rs_alloc(NU, &ok);
  k->Zm = rs_alloc((long)Np * nx, &ok);
  k->X = rs_alloc((long)Np * nx, &ok);
  k->Dall = rs_alloc((long)(Np + 1) * nb, &ok);
  k->D = rs_alloc((long)Np * nb, &ok);
  k->drift = rs_alloc((long)Np * nx, &ok);
  k->pdd = rs_alloc((long)Np * nx, &ok);
  k->Xfree = rs_alloc((long)Np * nx, &ok);
  k->lst = rs_alloc(nr, &ok);
  k->ust = rs_alloc(nr, &ok);
  k->dd = rs_alloc((long)(Np + 1) * nb, &ok);
  k->ref = rs_alloc(nx, &ok);
  k->Ustage = rs_alloc(NU, &ok);
  k->Jxc = rs_alloc((long)Np * nu * nx, &ok);
  k->Jdc = rs_alloc((long)Np * nu * nb, &ok);
  k->Kd = rs_alloc((long)Np * nu * nb, &ok);
  k->ry = rs_alloc(2L * nx, &ok);
  k->pz = rs_alloc(nx, &ok);
  k->Adn = rs_alloc((long)Np * nx * nx, &ok);
  k->Bdn = rs_alloc((long)Np * nx * nu, &ok);
  k->E1n = rs_alloc((long)Np * nx * nb, &ok);
  k->E2n = rs_alloc((long)Np * nx * nb, &ok);
  k->arg = calloc(sa > 4 ? sa : 4, sizeof(double*));
  k->res = calloc(sr > 3 ? sr : 3, sizeof(double*));
  k->iw = calloc(si > 0 ? si : 1, sizeof(int));
  k->w = calloc(sw > 0 ? sw : 1, sizeof(double));
  if (!ok || !cond || !k->arg || !k->res || !k->iw || !k->w) {
    flatmpc_rows_step_free(k);
    return NULL;
  }
  return k;
}

double* flatmpc_rows_step_field(flatmpc_rows_step_t* k, int id, int* n) {
  if (id < 0 || id >= N_FIELDS) return NULL;
  *n = k->n[id];
  return k->f[id];
}

/* y (rows) = A (rows x cols, row-major) x, added to y when add; four rows at a time (each row's sum from its
 * start value in column order, the same result as one row at a time; four addition chains at once). per > 0:
 * A is causal in blocks of per rows, row block i's entries from column (i + 1) nu on zeros, left out of the
 * sums (exact zeros: the same sums); per = 0: every column. */
static void mv_causal(const double* A, const double* x, double* y, int rows, int cols, int add, int per, int nu) {
  int i = 0, j;
  for (; i + 4 <= rows; i += 4) {
    const double *a0 = A + (long)i * cols, *a1 = a0 + cols, *a2 = a1 + cols, *a3 = a2 + cols;
    const int e0 = per ? ((i + 3) / per + 1) * nu : cols, e = e0 < cols ? e0 : cols;
    double s0 = add ? y[i] : 0.0, s1 = add ? y[i + 1] : 0.0, s2 = add ? y[i + 2] : 0.0, s3 = add ? y[i + 3] : 0.0;
    for (j = 0; j < e; j++) {
      s0 += a0[j] * x[j];
      s1 += a1[j] * x[j];
      s2 += a2[j] * x[j];
      s3 += a3[j] * x[j];
    }
    y[i] = s0;
    y[i + 1] = s1;
    y[i + 2] = s2;
    y[i + 3] = s3;
  }
  for (; i < rows; i++) {
    const int e0 = per ? (i / per + 1) * nu : cols, e = e0 < cols ? e0 : cols;
    double s = add ? y[i] : 0.0;
    const double* a = A + (long)i * cols;
    for (j = 0; j < e; j++) s += a[j] * x[j];
    y[i] = s;
  }
}

static void mv(const double* A, const double* x, double* y, int rows, int cols, int add) {
  mv_causal(A, x, y, rows, cols, add, 0, 0);
}

/* the drift of the u-held prediction for [dbar; preview] (has_drift), once per step (hold.drift_prediction's
 * Pd [dbar; preview], by its recursion over the stages: flatmpc_condense_drift) */
static void drift_pd(flatmpc_rows_step_t* k) {
  int Np = k->Np, nb = k->nb;
  memset(k->pdd, 0, sizeof(double) * Np * k->nx);
  if (k->f[F_FLAGS][3] == 0.0) return;
  memcpy(k->dd, k->f[F_DBAR], sizeof(double) * nb);
  memcpy(k->dd + nb, k->f[F_DPRED], sizeof(double) * Np * nb);
  flatmpc_condense_drift(k->cond, k->f[F_AD], k->f[F_E1], k->f[F_E2], k->dd, k->pdd);
}

/* drift_z = Pd [dbar; preview] + Zr (Zr_valid): the u-held prediction's move (nonlinear._drift_z) */
static void drift_z(flatmpc_rows_step_t* k) {
  int i, n = k->Np * k->nx;
  const int zr = k->f[F_FLAGS][1] != 0.0;
  for (i = 0; i < n; i++) k->drift[i] = k->pdd[i] + (zr ? k->f[F_ZR][i] : 0.0);
}

#ifndef RS_NO_RESIDUAL
/* Whether the inputs the plan asks for (Ustage, stage-major) are within u_lo..u_hi widened by one span on each side
 * (prediction.PLAN_BEYOND_LIMITS): along a plan far beyond the limits the plant's sample measures the plan's
 * infeasibility, not the model's error, and the residual is left out (prediction._plan_within_limits). A NaN input
 * is not within. */
static int plan_within_limits(const flatmpc_rows_step_t* k) {
  int i, a, nu = k->nu;
  for (i = 0; i < k->Np; i++)
    for (a = 0; a < nu; a++) {
      double lo = k->f[F_ULO][a], hi = k->f[F_UHI][a], tol = 1.0 * (hi - lo), u = k->Ustage[i * nu + a];
      if (!(u >= lo - tol && u <= hi + tol)) return 0;
    }
  return 1;
}
#endif

/* z = M x + z0 + N dbar and the shifted previous plan Vp (zeros before any plan): every step's start */
static void rs_start(flatmpc_rows_step_t* k) {
  int i, nx = RS_NX(k), nu = RS_NU(k), nb = RS_NB(k), NU = k->NU;
  double* z = k->f[F_Z];
  mv(k->f[F_M], k->f[F_X], z, nx, nx, 0);
  for (i = 0; i < nx; i++) z[i] += k->f[F_Z0][i];
  if (nb) mv(k->f[F_N], k->f[F_DBAR], z, nx, nb, 1);
  if (k->f[F_FLAGS][0] != 0.0) {
    memcpy(k->Vp, k->f[F_PLAN] + nu, sizeof(double) * (NU - nu));
    memcpy(k->Vp + NU - nu, k->f[F_PLAN] + NU - nu, sizeof(double) * nu);
  } else {
    memset(k->Vp, 0, sizeof(double) * NU);
  }
}

/* The stage of old that stage i of K is compared with: itself, or (shift) the next one, the last repeated. */
static int rs_old_stage(int i, int stages, int shift) {
  if (!shift) return i;
  return i + 1 < stages ? i + 1 : stages - 1;
}

/* The largest |K - old| over the stages (each nu x nx) relative to the largest entry of each column of old
 * (RunningPrediction.moved) */
static double rs_moved(flatmpc_rows_step_t* k, const double* K, const double* old, int stages, int shift) {
  int i, a, j, nx = RS_NX(k), nu = RS_NU(k);
  double worst = 0.0, mref = 0.0;
  for (j = 0; j < nx; j++) {
    double r = 0.0;
    for (i = 0; i < stages; i++) {
      const int src = rs_old_stage(i, stages, shift);
      for (a = 0; a < nu; a++) {
        double v = fabs(old[((long)src * nu + a) * nx + j]);
        if (v > r) r = v;
      }
    }
    k->ref[j] = r;
  }
  for (j = 0; j < nx; j++) if (k->ref[j] > mref) mref = k->ref[j];
  for (j = 0; j < nx; j++) {
    double floor_ = 1e-12 * mref + 1e-300;
    if (k->ref[j] < floor_) k->ref[j] = floor_;
  }
  for (i = 0; i < stages; i++) {
    const int src = rs_old_stage(i, stages, shift);
    for (a = 0; a < nu; a++)
      for (j = 0; j < nx; j++) {
        double d = fabs(K[((long)i * nu + a) * nx + j] - old[((long)src * nu + a) * nx + j]) / k->ref[j];
        if (d > worst) worst = d;
      }
  }
  return worst;
}

#ifdef FLATMPC_RS_FIXED_HOLD
int flatmpc_rows_step_begin(flatmpc_rows_step_t* k) {
  double t0 = rs_now();
  rs_start(k);
  drift_pd(k); /* the constructed stage hold's drift of [dbar; preview] (the rows' free part) */
  k->f[F_PROF][0] = rs_now() - t0;
  return FLATMPC_ROWS_CONTINUE;
}
#elif defined(FLATMPC_RS_STATE_HOLD)
int flatmpc_rows_step_begin(flatmpc_rows_step_t* k) {
  int i, a, b, j, nx = RS_NX(k), nu = RS_NU(k), nb = RS_NB(k), Np = k->Np, finite = 1;
  const double* S = k->f[F_S];
  double *K = k->f[F_KC], t0 = rs_now();
  rs_start(k);
  drift_pd(k); /* the hold in use's drift of [dbar; preview] */
  /* the feedback's Jacobians at x and the last applied u: Jx (nu, nx), Jd (nu, nb) column-major */
  k->arg[0] = k->f[F_X];
  k->arg[1] = k->f[F_ULAST];
  k->arg[2] = k->f[F_DBAR];
  k->arg[3] = k->p;
  k->res[0] = k->Jxc;
  k->res[1] = k->Jdc;
  flatmpc_step_holdjac(k->arg, k->res, k->iw, k->w, 0);
  for (a = 0; a < nu; a++) { /* K = Jx S, and Jx, Jd row-major for the caller (stage 0) */
    for (j = 0; j < nx; j++) {
      double s = 0.0;
      for (b = 0; b < nx; b++) s += k->Jxc[(long)b * nu + a] * S[b * nx + j];
      K[(long)a * nx + j] = s;
      k->f[F_JX][(long)a * nx + j] = k->Jxc[(long)j * nu + a];
      finite &= (s - s == 0.0);
    }
    for (j = 0; j < nb; j++) k->f[F_JD][(long)a * nb + j] = k->Jdc[(long)j * nu + a];
  }
  k->f[F_PROF][0] = rs_now() - t0;
  if (!finite) return FLATMPC_ROWS_CONTINUE; /* a singular point: the prediction in use kept */
  if (rs_moved(k, K, k->f[F_HOLDK], 1, 0) <= k->tol) return FLATMPC_ROWS_CONTINUE;
  for (i = 1; i < Np; i++) /* the one feedback at every stage */
    memcpy(K + (long)i * nu * nx, K, sizeof(double) * nu * nx);
  return FLATMPC_ROWS_NEED_HOLD;
}
#else
int flatmpc_rows_step_begin(flatmpc_rows_step_t* k) {
  int i, a, b, j, nx = RS_NX(k), nu = RS_NU(k), nb = RS_NB(k), Np = k->Np, NU = k->NU, finite = 1;
  const double *x = k->f[F_X], *dbar = k->f[F_DBAR], *S = k->f[F_S], *Dr = k->f[F_DR];
  double *z = k->f[F_Z], *K = k->f[F_KC], *old = k->f[F_HOLDK];
  double t0 = rs_now();
  rs_start(k);
  /* Z = Phi z + Psi Vp (+ the drift), the stage starts X and dbar over the horizon */
  mv(k->f[F_PHI], z, k->Zm, Np * nx, nx, 0);
  mv_causal(k->f[F_PSI], k->Vp, k->Zm, Np * nx, NU, 1, nx, nu); /* z_{i+1}: the plan's first (i + 1) nu */
  memcpy(k->Dall, dbar, sizeof(double) * nb);
  memcpy(k->Dall + nb, k->f[F_DPRED], sizeof(double) * Np * nb);
  drift_pd(k);
  if (k->f[F_FLAGS][3] != 0.0) {
    drift_z(k);
    for (i = 0; i < Np * nx; i++) k->Zm[i] += k->drift[i];
  }
  memcpy(k->X, x, sizeof(double) * nx);
  for (i = 0; i + 1 < Np; i++)
    for (a = 0; a < nx; a++) {
      double s = 0.0;
      for (b = 0; b < nx; b++) s += S[a * nx + b] * (k->Zm[i * nx + b] - k->f[F_Z0][b]); /* x = S (z - z0) + Dr dbar */
      for (b = 0; b < nb; b++) s += Dr[a * nb + b] * k->Dall[(i + 1) * nb + b];
      k->X[(i + 1) * nx + a] = s;
    }
  /* the feedback's Jacobians along the plan: U, Jx (nu, nx Np), Jd (nu, nb Np), stages as columns */
  k->arg[0] = k->X;
  k->arg[1] = k->Vp;
  k->arg[2] = k->Dall; /* D: dbar at the stage starts = the first Np rows of Dall */
  k->arg[3] = k->p;
  k->res[0] = k->Ustage;
  k->res[1] = k->Jxc;
  k->res[2] = k->Jdc;
  flatmpc_step_holdjac(k->arg, k->res, k->iw, k->w, 0);
  for (i = 0; i < Np; i++) /* K_i = Jx_i S, and Jx, Jd stage-major for the caller */
    for (a = 0; a < nu; a++) {
      for (j = 0; j < nx; j++) {
        double s = 0.0;
        for (b = 0; b < nx; b++) s += k->Jxc[((long)i * nx + b) * nu + a] * S[b * nx + j];
        K[((long)i * nu + a) * nx + j] = s;
        k->f[F_JX][((long)i * nu + a) * nx + j] = k->Jxc[((long)i * nx + j) * nu + a];
        finite &= (s - s == 0.0);
      }
      for (j = 0; j < nb; j++) k->f[F_JD][((long)i * nu + a) * nb + j] = k->Jdc[((long)i * nb + j) * nu + a];
    }
  k->f[F_PROF][0] = rs_now() - t0;
  if (!finite) return FLATMPC_ROWS_CONTINUE;
  /* moved: against the last step's K, shifted by a stage */
  return rs_moved(k, K, old, Np, 1) > k->tol ? FLATMPC_ROWS_NEED_HOLD : FLATMPC_ROWS_CONTINUE;
}
#endif

int flatmpc_rows_step_finish(flatmpc_rows_step_t* k, int accepted, int* solves) {
  int i, a, b, c, nx = RS_NX(k), nu = RS_NU(k), nb = RS_NB(k), Np = k->Np, NU = k->NU, nr = k->nr, nc = k->nc, flag;
  const double *x = k->f[F_X], *dbar = k->f[F_DBAR], *S = k->f[F_S], *Dr = k->f[F_DR], *dpred = k->f[F_DPRED];
  double *z = k->f[F_Z], *gs = k->f[F_GSOUT], *H = NULL, chk = 0.0, t0 = rs_now(), t1;
  *solves = 0;
  if (accepted) { /* the caller re-condensed: the new K in use, the new Hessian and drift matrix */
    memcpy(k->f[F_HOLDK], k->f[F_KC], sizeof(double) * Np * nu * nx);
    k->f[F_FLAGS][2] = 1.0;
    drift_pd(k);
  }
  if (k->f[F_REFF][0] != 0.0 && (k->f[F_REFF][1] != 0.0 || accepted)) { /* the reference terms at this W3 */
    flatmpc_rows_ref_grad(nx, nu, Np, k->f[F_W3], k->f[F_Q3], S, k->f[F_R], k->f[F_DV], k->f[F_CSCALE][0],
                          k->f[F_REF], k->f[F_REF] + (long)Np * nx, k->ry, k->f[F_GREF]);
    k->f[F_REFF][1] = 0.0;
  }
#ifndef RS_NO_RESIDUAL
  if (k->resid) { /* the residual along the plan, every step, where the plant can follow the plan */
    if (k->f[F_FLAGS][2] != 0.0) /* a new prediction (re-condensed, or loaded by the caller): Gr's zero pattern */
      flatmpc_residual_ranges(k->resid, k->f[F_GR]);
    if (plan_within_limits(k) &&
        flatmpc_residual_eval(k->resid, k->X, k->Ustage, k->Vp, k->Dall, k->f[F_AD], k->f[F_BD], k->f[F_E1],
                              k->f[F_E2], k->f[F_GR], k->f[F_ZR], k->f[F_GRES]))
      k->f[F_FLAGS][1] = 1.0;
    else
      k->f[F_FLAGS][1] = 0.0;
  }
#endif
  t1 = rs_now();
  k->f[F_PROF][1] = t1 - t0;
  /* gs = Fs z + Gs preview + Gds dbar + g0s (+ the residual's gradient) */
  mv(k->f[F_FS], z, gs, NU, nx, 0);
  mv(k->f[F_GS], dpred, gs, NU, Np * nb, 1);
  if (nb) mv(k->f[F_GDS], dbar, gs, NU, nb, 1);
  {
    const int zr = k->f[F_FLAGS][1] != 0.0, rf = k->f[F_REFF][0] != 0.0;
    for (i = 0; i < NU; i++) /* (g0s + g_ref) + g_res: the sums of the controller._write_g0s */
      gs[i] += (rf ? k->f[F_G0S][i] + k->f[F_GREF][i] : k->f[F_G0S][i]) + (zr ? k->f[F_GRES][i] : 0.0);
  }
  for (i = 0; i < NU; i++) chk += gs[i];
  for (i = 0; i < nx; i++) chk += z[i];
  if (chk - chk != 0.0) return FLATMPC_ROWS_NONFINITE;
  /* the drift with this step's residual, in x through S */
  drift_z(k);
  /* state rows: l = (lo - off) rs, off = Kz z + Kd dbar_i + a' S drift_i */
  if (nr) {
    for (i = 0; i < nr; i++) {
      double s = 0.0;
      for (a = 0; a < nx; a++) s += k->f[F_KZ][(long)i * nx + a] * z[a];
      k->lst[i] = s;
    }
    for (i = 0; i < Np; i++)
      for (c = 0; c < nc; c++) {
        double s = 0.0;
        for (b = 0; b < nb; b++) s += dpred[i * nb + b] * k->f[F_KD][c * nb + b];
        for (a = 0; a < nx; a++) {
          double sx = 0.0;
          for (b = 0; b < nx; b++) sx += k->drift[i * nx + b] * S[a * nx + b];
          s += sx * k->f[F_A][c * nx + a];
        }
        k->lst[i * nc + c] += s;
      }
    for (i = 0; i < nr; i++) {
      double off = k->lst[i], r = k->f[F_RS][i];
      k->lst[i] = (k->f[F_LO][i] - off) * r;
      k->ust[i] = (k->f[F_HI][i] - off) * r;
    }
  }
  /* the rows' free part of x_i: Phi_i z through S, dbar_i through Dr, the drift through S */
  for (i = 0; i < Np; i++) {
    for (b = 0; b < nx; b++) { /* Phi_i z, once per stage */
      double pz = 0.0;
      for (c = 0; c < nx; c++) pz += k->f[F_PHI][((long)i * nx + b) * nx + c] * z[c];
      k->pz[b] = pz - k->f[F_Z0][b]; /* x = S (z - z0) + Dr dbar: the state map's offset */
    }
    for (a = 0; a < nx; a++) {
      double s = 0.0;
      for (b = 0; b < nx; b++) s += k->pz[b] * S[a * nx + b];
      for (b = 0; b < nb; b++) s += dpred[i * nb + b] * Dr[a * nb + b];
      for (b = 0; b < nx; b++) s += k->drift[i * nx + b] * S[a * nx + b];
      k->Xfree[i * nx + a] = s;
    }
  }
  memcpy(k->D, dbar, sizeof(double) * nb);
  if (Np > 1) memcpy(k->D + nb, dpred, sizeof(double) * (Np - 1) * nb);
  if (k->f[F_FLAGS][2] != 0.0) H = k->f[F_HS];
  t0 = rs_now();
  k->f[F_PROF][2] = t0 - t1;
  flag = flatmpc_force_qp_first(k->force, x, k->Xfree, k->f[F_W3], k->D, k->Vp, gs, H, k->f[F_AST], k->lst,
                                k->ust, k->f[F_XQP]);
  k->f[F_FLAGS][2] = 0.0;
  *solves = 1;
  t1 = rs_now();
  k->f[F_PROF][3] = t1 - t0;
  if (k->n_more) {
    int more = 0;
    flag = flatmpc_force_qp_relinearize(k->force, flag, k->n_more, k->f[F_XQP], &more);
    *solves += more;
  }
  t0 = rs_now();
  k->f[F_PROF][4] = t0 - t1;
  if (flag == 1 || flag == 2) { /* the plan, and u = input_map(x, v_0, dbar) */
    for (i = 0; i < NU; i++) k->f[F_PLAN][i] = k->f[F_DV][i] * k->f[F_XQP][i];
    k->f[F_FLAGS][0] = 1.0;
    k->arg[0] = x;
    k->arg[1] = k->f[F_PLAN];
    k->arg[2] = dbar;
    k->arg[3] = k->p;
    k->res[0] = k->f[F_U];
    k->res[1] = k->f[F_SCREEN]; /* the decoupling check's screen at u (flatmpc_step_umap's second output) */
    flatmpc_step_umap(k->arg, k->res, k->iw, k->w, 0);
    k->f[F_UOK][0] = 1.0; /* finite and within the input limits: nothing for the caller to clip */
    for (i = 0; i < nu; i++) {
      double ui = k->f[F_U][i];
      if (!(ui >= k->f[F_ULO][i] && ui <= k->f[F_UHI][i])) k->f[F_UOK][0] = 0.0;
    }
  } else {
    k->f[F_UOK][0] = 0.0;
  }
  k->f[F_PROF][5] = rs_now() - t0;
  return flag;
}

int flatmpc_rows_step_recondense(flatmpc_rows_step_t* k) {
  int i, a, j, b, sq = 0, nx = RS_NX(k), nu = RS_NU(k), nb = RS_NB(k), Np = k->Np;
  const double *Jx = k->f[F_JX], *Jd = k->f[F_JD], *Dr = k->f[F_DR];
#ifdef FLATMPC_RS_STATE_HOLD
  const int stages = 1; /* one feedback for the horizon */
#else
  const int stages = Np;
#endif
  /* Kd_i = Jx_i Dr + Jd_i (hold.feedback_at) */
  for (i = 0; i < stages; i++)
    for (a = 0; a < nu; a++)
      for (j = 0; j < nb; j++) {
        const long r = (long)i * nu + a;
        double s = 0.0;
        for (b = 0; b < nx; b++) s += Jx[r * nx + b] * Dr[(long)b * nb + j];
        k->Kd[r * nb + j] = s + Jd[r * nb + j];
      }
#ifdef FLATMPC_RS_STATE_HOLD
  if (!flatmpc_condense_hold_once(k->cond, k->f[F_KC], k->Kd, k->Adn, k->Bdn, k->E1n, k->E2n, &sq)) {
#else
  if (!flatmpc_condense_hold(k->cond, k->f[F_KC], k->Kd, k->Adn, k->Bdn, k->E1n, k->E2n, &sq)) {
#endif
    k->f[F_INFO][3] = sq;
    return 0;
  }
  k->f[F_INFO][3] = sq;
  memcpy(k->f[F_AD], k->Adn, sizeof(double) * Np * nx * nx);
  memcpy(k->f[F_BD], k->Bdn, sizeof(double) * Np * nx * nu);
  memcpy(k->f[F_E1], k->E1n, sizeof(double) * Np * nx * nb);
  memcpy(k->f[F_E2], k->E2n, sizeof(double) * Np * nx * nb);
  k->f[F_FLAGS][3] = (double)flatmpc_condense_run_held(
      k->cond, k->f[F_AD], k->f[F_BD], k->f[F_E1], k->f[F_E2], k->f[F_PHI], k->f[F_PSI], k->f[F_W3],
      k->f[F_HS], k->f[F_FS], k->f[F_GS], k->f[F_GDS], k->f[F_G0S], k->f[F_GR], k->f[F_KZ], k->f[F_AST]);
  return 1;
}

int flatmpc_rows_step_step(flatmpc_rows_step_t* k) {
  int solves = 0, flag, moved, accepted = 0;
  double t0;
  k->f[F_PROF][6] = 0.0;
  k->f[F_INFO][3] = 0.0;
  moved = flatmpc_rows_step_begin(k) == FLATMPC_ROWS_NEED_HOLD;
  if (moved) {
    t0 = rs_now();
    accepted = flatmpc_rows_step_recondense(k);
    k->f[F_PROF][6] = rs_now() - t0;
  }
  flag = flatmpc_rows_step_finish(k, accepted, &solves);
  k->f[F_INFO][0] = solves;
  k->f[F_INFO][1] = moved;
  k->f[F_INFO][2] = accepted;
  return flag;
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif
