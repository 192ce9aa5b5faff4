/* flatmpc_nl_parts: the state and the linear algebra of flatmpc_nl_step.c (part of flatmpc, MIT): the chain
 * along a plan, the plant's samples, the flat LQR law's plan, the merit and one QP on a linearized prediction,
 * mirroring controllers/mpc_df/iterated.py and merit.py (_law_plan, _merit, _linearized_qp, _settled), rows.py's rows and
 * nonlinear.py's condensed cost term by term. Static functions for the one translation unit of
 * flatmpc_nl_step.c, which includes this file once. */
#ifndef FLATMPC_NL_PARTS_H
#define FLATMPC_NL_PARTS_H
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "flatmpc_clock.h"
#include "flatmpc_nl_step.h"

typedef int (*nl_fn)(const double** arg, double** res, int* iw, double* w, int mem);
typedef int (*nl_work)(int* sz_arg, int* sz_res, int* sz_iw, int* sz_w);
int flatmpc_nl_lin(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_nl_lin_work(int*, int*, int*, int*);
int flatmpc_nl_ff(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_nl_ff_work(int*, int*, int*, int*);
int flatmpc_nl_holdjac(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_nl_holdjac_work(int*, int*, int*, int*);
int flatmpc_nl_hexp(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_nl_hexp_work(int*, int*, int*, int*);
int flatmpc_nl_acc(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_nl_acc_work(int*, int*, int*, int*);
int flatmpc_nl_accx(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_nl_accx_work(int*, int*, int*, int*);
int flatmpc_nl_u(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_nl_u_work(int*, int*, int*, int*);
int flatmpc_nl_umap(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_nl_umap_work(int*, int*, int*, int*);
int flatmpc_rows_alpha(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_rows_alpha_work(int*, int*, int*, int*);

/* The rest built at -O3 under GCC whatever the flags of the library around it (a library with large generated
 * functions is built at -O1 for their compile time): these short loops vectorize there (the element-wise
 * ones, with alias checks), with the same results, GCC reordering no floating-point sum without
 * -ffast-math. */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("O3")
#endif

/* The sizes: compiled in when FLATMPC_NL_SIZES is defined (with FLATMPC_NL_NX, _NU, _NB, _NP, _NC, _NK: the
 * in-process library, built per controller; flatmpc_nl_step_new refuses other sizes), so that the loops over
 * them unroll and vectorize (the same operations in the same order: the same results); read from the state
 * otherwise (the export). */
#ifdef FLATMPC_NL_SIZES
#define NLS_nx(k) FLATMPC_NL_NX
#define NLS_nu(k) FLATMPC_NL_NU
#define NLS_nb(k) FLATMPC_NL_NB
#define NLS_Np(k) FLATMPC_NL_NP
#define NLS_NU(k) (FLATMPC_NL_NP * FLATMPC_NL_NU)
#define NLS_nc(k) FLATMPC_NL_NC
#define NLS_nr(k) (FLATMPC_NL_NP * FLATMPC_NL_NC)
#define NLS_nK(k) FLATMPC_NL_NK
#else
#define NLS_nx(k) ((k)->nx)
#define NLS_nu(k) ((k)->nu)
#define NLS_nb(k) ((k)->nb)
#define NLS_Np(k) ((k)->Np)
#define NLS_NU(k) ((k)->NU)
#define NLS_nc(k) ((k)->nc)
#define NLS_nr(k) ((k)->nr)
#define NLS_nK(k) ((k)->nK)
#endif

/* The fields by id (flatmpc/cgen/nonlinear_step.py's FIELDS, in this order). */
enum {
  F_P, F_DV, F_Q3, F_RBAR, F_A, F_LO, F_HI, F_WIDTH, F_RSCALE, F_UMIN, F_UMAX, F_VMIN, F_VMAX, F_KZ, F_AD, F_BD,
  F_ZEQ, F_PHI, F_PSI, F_HOLDK, F_X, F_DBAR, F_DPRED, F_REFX, F_REFV, F_ZREF, F_PLAN, F_FLAGS, F_U, F_SCREEN,
  F_UOK, F_ULO, F_UHI, F_Z, F_GS, F_HS, F_XRES, F_STATUS, F_K, F_JX, F_JD, F_DRS, F_S, F_HEXPD, F_HEXPC, F_DHOLD,
  F_PROF, F_CALLS, F_N
};

/* The last step's profile (field "prof", wall time [s]): the phases of the step, then the parts they share. */
enum {
  P_TOTAL, P_START, P_FEEDBACK, P_REDISC, P_CHAIN, P_STARTS, P_SAMPLED, P_OUTPUT, /* phases, in step order */
  P_PLANLIN, P_SAMPLE_JAC, P_SAMPLE, P_MERIT, P_QP, P_QP_SOLVE, P_N               /* parts, across phases */
};
/* The last step's calls (field "calls"): from_flat along a plan, samples with and without their Jacobians
 * along a plan, merits, QPs. */
enum { C_PLANLIN, C_SAMPLE_JAC, C_SAMPLE, C_MERIT, C_QP, C_N };

#define nl_now flatmpc_now /* wall time [s] for the profile (flatmpc_clock.h) */

/* the merits kept per step (merit) */
#define NL_MERITS 4
/* a decrease of the merit within rounding is none (merit.MERIT_RTOL) */
#define MERIT_RTOL 1e-9
static const double BACKTRACK[7] = {1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625};

struct flatmpc_nl_step {
  int nx, nu, nb, n_p, Np, NU, nc, nr, nK, m, ns, L, n_hexp;
  int has_hold, sampled, has_ref, has_law, preview, soft_state, every_step, merit_rho, warm, converged;
  int estimated; /* the last samples' iterations ended on next_settles (a timing hint only: no value depends on it) */
  double lin_tol, hold_tol, cs, l1, l2;
  double rho;  /* the hard rows' merit weight in the samples' iterations (merit.MERIT_WEIGHT) */
  int use_rho; /* 1: the merit weighs the hard rows by rho (the samples' iterations), 0: by l1, l2 */
  flatmpc_force_qp_t* fq;
  int* soft;
  int* hard;   /* m: 1 for a hard row, 0 for a soft one */
  double *ym, *fsc; /* m, nK nu: the last QP's row multipliers and actuator row scales (multiplier_weight) */
  double* f[F_N];
  int fn[F_N];
  const double** arg;
  double** res;
  int* iw;
  double* w;
  /* scratch */
  double *Jxl, *Jdl, *lu, *Dr, *D, *Dst, *Dsm, *Vlin, *V0, *Vlaw, *Vc, *Vs, *Vqp, *Vtry, *Vnew, *base, *Zl, *X, *S3, *Dr3,
      *cas1, *cas2, *cas3, *W3, *W3t, *fr, *e, *qe, *QW, *H, *rows, *As, *ls, *us, *xq, *Xt, *Xb, *Ab,
      *Bb, *st, *U, *q, *h, *dummy, *zi, *hK, *hKd, *hAd, *hBd, *hE1, *hE2, *hEb, *hnorm,
      *hh, *sq;
  int law_state; /* 0 not computed, 1 a plan, -1 none */
  int have_c, flag_c, have_s, flag_s, solves;
  double t_begin, t_phase; /* the profile's clock at the step's start and at its current phase's */
  double* mc;               /* NL_MERITS points [X (Np nx), V (NU), merit] (merit) */
  double* Rref;             /* Rbar v_ref (NU), the step's (ref_terms) */
  int n_mc, i_mc;           /* points kept this step, the next slot */
  void* mem[160];
  int n_mem;
};

static void* nl_alloc(flatmpc_nl_step_t* k, long n, size_t size, int* ok) {
  void* p = calloc(n > 0 ? (size_t)n : 1, size);
  if (!p) *ok = 0;
  if (k->n_mem < 160) k->mem[k->n_mem++] = p;
  else { free(p); p = NULL; *ok = 0; }
  return p;
}

/* Rbar v_ref for the step (the merit's and the condensed cost's reference term; v_ref is constant over it). */
static void ref_terms(flatmpc_nl_step_t* k) {
  int n, c, NU = NLS_NU(k);
  const double *R = k->f[F_RBAR], *v = k->f[F_REFV];
  for (n = 0; n < NU; n++) {
    double s = 0.0;
    for (c = 0; c < NU; c++) s += R[n * NU + c] * v[c];
    k->Rref[n] = s;
  }
}

/* The phase id of the profile ends now: the time since the last phase's end added to it. */
static void phase(flatmpc_nl_step_t* k, int id) {
  double t = nl_now();
  k->f[F_PROF][id] += t - k->t_phase;
  k->t_phase = t;
}

static int cas(flatmpc_nl_step_t* k, nl_fn fn, const double* a0, const double* a1, const double* a2,
               const double* a3, double* r0, double* r1, double* r2) {
  k->arg[0] = a0; k->arg[1] = a1; k->arg[2] = a2; k->arg[3] = a3;
  k->res[0] = r0; k->res[1] = r1; k->res[2] = r2;
  return fn(k->arg, k->res, k->iw, k->w, 0);
}

static int nl_finite(const double* a, long n) {
  long i;
  for (i = 0; i < n; i++)
    if (a[i] - a[i] != 0.0) return 0;
  return 1;
}

static double lowered(double m) { return m - m == 0.0 ? m - MERIT_RTOL * fabs(m) : m; }

static double pmax(double a, double b) { return (a != a || b != b) ? NAN : (a > b ? a : b); }

static void sizes(flatmpc_nl_step_t* k, nl_work fw, int* a, int* r, int* iw, int* w) {
  int sa, sr, si, sw;
  fw(&sa, &sr, &si, &sw);
  if (sa > *a) *a = sa;
  if (sr > *r) *r = sr;
  if (si > *iw) *iw = si;
  if (sw > *w) *w = sw;
  (void)k;
}

#define PTR(a) ((a) ? (a) : k->dummy)

/* S = Jx^-1 (LU with partial pivoting, as LAPACK's gesv on the identity); NaN where singular. */
static void inverse(flatmpc_nl_step_t* k, const double* Jcm, double* S) {
  int n = NLS_nx(k), i, j, c, piv[64];
  double* a = k->lu;
  for (i = 0; i < n; i++)
    for (j = 0; j < n; j++) a[i * n + j] = Jcm[i + n * j];
  for (c = 0; c < n; c++) {
    int p = c;
    for (i = c + 1; i < n; i++)
      if (fabs(a[i * n + c]) > fabs(a[p * n + c])) p = i;
    piv[c] = p;
    if (a[p * n + c] == 0.0) {
      for (i = 0; i < n * n; i++) S[i] = NAN;
      return;
    }
    if (p != c)
      for (j = 0; j < n; j++) {
        double t = a[c * n + j];
        a[c * n + j] = a[p * n + j];
        a[p * n + j] = t;
      }
    for (i = c + 1; i < n; i++) {
      a[i * n + c] /= a[c * n + c];
      for (j = c + 1; j < n; j++) a[i * n + j] -= a[i * n + c] * a[c * n + j];
    }
  }
  for (j = 0; j < n; j++) { /* column j of the inverse: P e_j, forward, backward */
    double* col = k->zi;
    for (i = 0; i < n; i++) col[i] = (i == j);
    for (c = 0; c < n; c++)
      if (piv[c] != c) {
        double t = col[c];
        col[c] = col[piv[c]];
        col[piv[c]] = t;
      }
    for (i = 0; i < n; i++)
      for (c = 0; c < i; c++) col[i] -= a[i * n + c] * col[c];
    for (i = n - 1; i >= 0; i--) {
      for (c = i + 1; c < n; c++) col[i] -= a[i * n + c] * col[c];
      col[i] /= a[i * n + i];
    }
    for (i = 0; i < n; i++) S[i * n + j] = col[i];
  }
}

static void shifted_plan(flatmpc_nl_step_t* k, double* out) {
  int nu = NLS_nu(k), NU = NLS_NU(k);
  const double* plan = k->f[F_PLAN];
  if (!k->f[F_FLAGS][0]) {
    memset(out, 0, sizeof(double) * NU);
    return;
  }
  memcpy(out, plan + nu, sizeof(double) * (NU - nu));
  memcpy(out + NU - nu, plan + NU - nu, sizeof(double) * nu);
}

/* The chain along V: Zl = base + Psi V; at every stage x_i = from_flat(Zl_i, dbar_i) and its derivatives,
 * S_i = (dz/dx)^-1 and Dr_i = -S_i dz/ddbar at x_i (the implicit function's, as from_flat_linearization). */
static void plan_lin(flatmpc_nl_step_t* k, const double* V) {
  int i, r, c, n, a, nx = NLS_nx(k), nb = NLS_nb(k), Np = NLS_Np(k), NU = NLS_NU(k);
  const double* Psi = k->f[F_PSI];
  const double* p = PTR(k->n_p ? k->f[F_P] : NULL);
  double t0 = nl_now();
  for (i = 0; i < Np; i++) {
    const double* Di = PTR(nb ? k->D + i * nb : NULL);
    double *Xi = k->X + i * nx, *Si = k->S3 + i * nx * nx;
    for (r = 0; r < nx; r++) {
      const double* q = Psi + ((long)i * nx + r) * NU;
      double s = 0.0;
      for (n = 0; n < NU; n++) s += q[n] * V[n];
      k->Zl[i * nx + r] = k->base[i * nx + r] + s;
    }
    cas(k, flatmpc_nl_ff, k->Zl + i * nx, Di, p, NULL, Xi, NULL, NULL);
    cas(k, flatmpc_nl_lin, Xi, Di, p, NULL, k->zi, k->Jxl, PTR(nb ? k->Jdl : NULL));
    inverse(k, k->Jxl, Si);
    for (r = 0; r < nx; r++)
      for (c = 0; c < nb; c++) {
        double s = 0.0;
        for (a = 0; a < nx; a++) s += Si[r * nx + a] * k->Jdl[a + nx * c];
        k->Dr3[(i * nx + r) * nb + c] = -s;
      }
  }
  k->f[F_PROF][P_PLANLIN] += nl_now() - t0;
  k->f[F_CALLS][C_PLANLIN] += 1.0;
}

static void chain_base(flatmpc_nl_step_t* k) {
  int i, r, c, nx = NLS_nx(k);
  const double *Phi = k->f[F_PHI], *z = k->f[F_Z];
  for (i = 0; i < NLS_Np(k); i++)
    for (r = 0; r < nx; r++) {
      double s = 0.0;
      for (c = 0; c < nx; c++) s += Phi[(i * nx + r) * nx + c] * z[c];
      k->base[i * nx + r] = s;
    }
}

/* The flat chain's LQR law rolled out from z (iterated._law_plan), cached for the step. */
static int law_plan(flatmpc_nl_step_t* k) {
  int i, a, j, nu = NLS_nu(k), nx = NLS_nx(k);
  double *zi = k->zi, *zn = k->zi + nx, *V = k->Vlaw;
  const double *K = k->f[F_KZ], *Ad = k->f[F_AD], *Bd = k->f[F_BD];
  if (k->law_state) return k->law_state > 0;
  if (!k->has_law) {
    k->law_state = -1;
    return 0;
  }
  memcpy(zi, k->f[F_Z], sizeof(double) * nx);
  for (i = 0; i < NLS_Np(k); i++) {
    const double* zr = k->has_ref ? k->f[F_ZREF] + (i ? i - 1 : 0) * nx : k->f[F_ZEQ];
    for (a = 0; a < nu; a++) {
      double s = 0.0, v;
      for (j = 0; j < nx; j++) s += K[a * nx + j] * (zi[j] - zr[j]);
      v = (k->has_ref ? k->f[F_REFV][i * nu + a] : 0.0) - s;
      if (v < k->f[F_VMIN][a]) v = k->f[F_VMIN][a];
      if (v > k->f[F_VMAX][a]) v = k->f[F_VMAX][a];
      V[i * nu + a] = v;
    }
    for (j = 0; j < nx; j++) {
      double s = 0.0, t = 0.0;
      for (a = 0; a < nx; a++) s += Ad[j * nx + a] * zi[a];
      for (a = 0; a < nu; a++) t += Bd[j * nu + a] * V[i * nu + a];
      zn[j] = s + t;
    }
    memcpy(zi, zn, sizeof(double) * nx);
  }
  k->law_state = nl_finite(V, NLS_NU(k)) ? 1 : -1;
  return k->law_state > 0;
}

/* The plant's samples along V from x, one sample at a time: X (Np, nx) into Xo, and (Wo not NULL) their
 * Jacobian W3 = dX/dV into Wo (condensing.varying_prediction of the samples' A_i, B_i). */
static void sample(flatmpc_nl_step_t* k, const double* V, double* Xo, double* Wo) {
  int i, r, c, n, nx = NLS_nx(k), nu = NLS_nu(k), NU = NLS_NU(k), nb = NLS_nb(k);
  const double* p = PTR(k->n_p ? k->f[F_P] : NULL);
  double t0 = nl_now();
  for (i = 0; i < NLS_Np(k); i++) {
    const double* xi = i ? Xo + (i - 1) * nx : k->f[F_X];
    const double* Di = PTR(nb ? k->Dsm + i * nb : NULL); /* the samples' dbar_i, dbar_i+1 */
    if (Wo) cas(k, flatmpc_nl_acc, xi, V + i * nu, Di, p, Xo + i * nx, k->Ab + (long)nx * nx * i, k->Bb + (long)nx * nu * i);
    else cas(k, flatmpc_nl_accx, xi, V + i * nu, Di, p, Xo + i * nx, NULL, NULL);
  }
  if (!Wo) {
    k->f[F_PROF][P_SAMPLE] += nl_now() - t0;
    k->f[F_CALLS][C_SAMPLE] += 1.0;
    return;
  }
  for (i = 0; i < NLS_Np(k); i++) { /* W_i = A_i W_{i-1}, + B_i on stage i */
    const double* A = k->Ab + (long)nx * nx * i;
    const double* B = k->Bb + (long)nx * nu * i;
    for (r = 0; r < nx; r++) { /* W_{i-1} reaches v_0 .. v_{i-1} only */
      double* wr = Wo + ((long)i * nx + r) * NU;
      for (n = 0; n < i * nu; n++) {
        double s = 0.0;
        for (c = 0; c < nx; c++) s += A[r + nx * c] * Wo[((long)(i - 1) * nx + c) * NU + n];
        wr[n] = s;
      }
      for (n = i * nu; n < NU; n++) wr[n] = 0.0;
      for (c = 0; c < nu; c++) wr[i * nu + c] += B[r + nx * c];
    }
  }
  k->f[F_PROF][P_SAMPLE_JAC] += nl_now() - t0;
  k->f[F_CALLS][C_SAMPLE_JAC] += 1.0;
}

/* The merit (merit._merit) of the samples X of the plan V. */
static double merit_of(flatmpc_nl_step_t* k, const double* X, const double* V) {
  int i, r, c, n, nx = NLS_nx(k), nu = NLS_nu(k), NU = NLS_NU(k), Np = NLS_Np(k), nr = NLS_nr(k), nc = NLS_nc(k);
  const double *Q = k->f[F_Q3], *R = k->f[F_RBAR], *refX = k->f[F_REFX], *W = k->f[F_WIDTH];
  double J = 0.0, vr = 0.0, s1 = 0.0, s2 = 0.0, sh = 0.0;
  for (i = 0; i < Np; i++)
    for (r = 0; r < nx; r++) {
      double er = X[i * nx + r] - (k->has_ref ? refX[i * nx + r] : 0.0);
      for (c = 0; c < nx; c++)
        J += er * Q[(i * nx + r) * nx + c] * (X[i * nx + c] - (k->has_ref ? refX[i * nx + c] : 0.0));
    }
  for (n = 0; n < NU; n++) {
    double s = 0.0;
    for (c = 0; c < NU; c++) s += R[n * NU + c] * V[c];
    vr += V[n] * s;
  }
  J += vr;
  if (k->has_ref) {
    double t = 0.0;
    for (n = 0; n < NU; n++) t += V[n] * k->Rref[n];
    J -= 2.0 * t;
  }
  if (!nr && !NLS_nK(k)) return J;
  for (i = 0; i < Np; i++)
    for (c = 0; c < nc; c++) {
      double rv = 0.0, ex;
      for (r = 0; r < nx; r++) rv += X[i * nx + r] * k->f[F_A][c * nx + r];
      ex = pmax(pmax(rv - k->f[F_HI][i * nc + c], k->f[F_LO][i * nc + c] - rv), 0.0) / W[i * nc + c];
      if (k->use_rho && k->hard[i * nc + c]) sh += ex;
      else {
        s1 += ex;
        s2 += ex * ex;
      }
    }
  if (NLS_nK(k)) { /* u_i = input_map(x_i, v_i, dbar_i) at the stage starts with actuator rows (the same values as
                 * the rows' linearization flatmpc_rows_alpha gives, without its Jacobians) */
    for (i = 0; i < NLS_nK(k); i++)
      cas(k, flatmpc_nl_u, i ? X + (i - 1) * nx : k->f[F_X], V + i * nu, PTR(NLS_nb(k) ? k->Dsm + i * NLS_nb(k) : NULL),
          PTR(k->n_p ? k->f[F_P] : NULL), k->U + i * nu, NULL, NULL);
    for (i = 0; i < NLS_nK(k) * nu; i++) {
      double ex = pmax(pmax(k->U[i] - k->f[F_UMAX][i % nu], k->f[F_UMIN][i % nu] - k->U[i]), 0.0) / W[nr + i];
      if (k->use_rho && k->hard[nr + i]) sh += ex;
      else {
        s1 += ex;
        s2 += ex * ex;
      }
    }
  }
  return k->use_rho ? J + (k->l1 * s1 + k->l2 * s2 + k->rho * sh) : J + (k->l1 * s1 + k->l2 * s2);
}

/* The largest multiplier of a hard row of the QP just solved, in the merit's units (merit._multiplier_weight):
 * cost per unit of the row's width, |y_r| width_r 2 cs times the state row's scale rs or 1 / the actuator row's
 * scale; 0 without hard rows. */
static double multiplier_weight(flatmpc_nl_step_t* k) {
  int r, nr = NLS_nr(k), m = k->m;
  const double *W = k->f[F_WIDTH], *rs = k->f[F_RSCALE];
  double best = 0.0;
  if (!m) return 0.0;
  flatmpc_force_qp_multipliers(k->fq, k->ym, NLS_nK(k) ? k->fsc : NULL);
  for (r = 0; r < m; r++) {
    double lam;
    if (!k->hard[r]) continue;
    lam = fabs(k->ym[r]) * W[r];
    lam = r < nr ? lam * rs[r] : lam / k->fsc[r - nr];
    lam *= 2.0 * k->cs;
    if (lam > best) best = lam;
  }
  return best;
}

/* merit.HARD_TOL: a start whose applied input exceeds a limit by more than this (relative to the limit's width)
 * takes a QP step that halves the excess even where the merit does not fall (sampled_iterations) */
#define NL_HARD_TOL 1e-6

/* The applied input's largest excess over its limits relative to their width (merit._merit_excess's second):
 * stage 0's u = input_map(x, v_0, dbar_0) (into k->U, which every user fills before it reads); 0 without input
 * limits. */
static double stage0_excess(flatmpc_nl_step_t* k, const double* V) {
  int i, nu = NLS_nu(k), nr = NLS_nr(k);
  const double* W = k->f[F_WIDTH];
  double h = 0.0;
  if (!NLS_nK(k)) return 0.0;
  cas(k, flatmpc_nl_u, k->f[F_X], V, PTR(NLS_nb(k) ? k->Dst : NULL), PTR(k->n_p ? k->f[F_P] : NULL), k->U, NULL,
      NULL);
  for (i = 0; i < nu; i++) {
    double ex = pmax(pmax(k->U[i] - k->f[F_UMAX][i], k->f[F_UMIN][i] - k->U[i]), 0.0) / W[nr + i];
    if (ex > h || ex != ex) h = ex; /* a NaN stays (numpy's max): it neither restores nor is restored */
  }
  return h;
}

/* The merit of (X, V), computed once per step for the same numbers: the last NL_MERITS points evaluated are
 * kept (a step's start plan, and each taken plan, is evaluated again on its samples with their Jacobians,
 * the same X; the input map's stage 0 reads the step's x, constant over the step). */
static double merit(flatmpc_nl_step_t* k, const double* X, const double* V) {
  int e, nX = NLS_Np(k) * NLS_nx(k), NU = NLS_NU(k);
  double t0 = nl_now(), m, *slot;
  for (e = 0; e < k->n_mc; e++) {
    const double* c = k->mc + (long)e * (nX + NU + 1);
    if (!memcmp(c, X, sizeof(double) * nX) && !memcmp(c + nX, V, sizeof(double) * NU)) {
      k->f[F_PROF][P_MERIT] += nl_now() - t0;
      return c[nX + NU];
    }
  }
  m = merit_of(k, X, V);
  slot = k->mc + (long)(k->i_mc % NL_MERITS) * (nX + NU + 1);
  memcpy(slot, X, sizeof(double) * nX);
  memcpy(slot + nX, V, sizeof(double) * NU);
  slot[nX + NU] = m;
  k->i_mc++;
  if (k->n_mc < NL_MERITS) k->n_mc++;
  k->f[F_PROF][P_MERIT] += nl_now() - t0;
  k->f[F_CALLS][C_MERIT] += 1.0;
  return m;
}

/* One QP on x_i = X_i + W3_i (V - Vlin) (iterated._linearized_qp), the actuator rows' input map at dbar Dq (Np, nb)
 * at the stage starts (the chain's Dst, the samples' Dsm): returns DAQP's flag, or NONFINITE. */
static int linearized_qp_of(flatmpc_nl_step_t* k, const double* X, const double* W3, const double* Vlin,
                            const double* Dq) {
  int i, r, c, n, j, nx = NLS_nx(k), nu = NLS_nu(k), NU = NLS_NU(k), Np = NLS_Np(k), nr = NLS_nr(k), nc = NLS_nc(k);
  const double *Q = k->f[F_Q3], *R = k->f[F_RBAR], *Dv = k->f[F_DV];
  double *gs = k->f[F_GS], *Hs = k->f[F_HS], *H = k->H, *rs = k->f[F_RSCALE];
  for (i = 0; i < Np; i++)
    for (r = 0; r < nx; r++) {
      const double* w = W3 + ((long)i * nx + r) * NU;
      double s = 0.0;
      for (n = 0; n < NU; n++) s += w[n] * Vlin[n];
      k->fr[i * nx + r] = X[i * nx + r] - s;
      k->e[i * nx + r] = k->fr[i * nx + r] - (k->has_ref ? k->f[F_REFX][i * nx + r] : 0.0);
    }
  for (i = 0; i < Np; i++) /* Q_i e_i and Q_i W_i */
    for (r = 0; r < nx; r++) {
      double s = 0.0;
      double* qw = k->QW + ((long)i * nx + r) * NU;
      for (c = 0; c < nx; c++) s += Q[(i * nx + r) * nx + c] * k->e[i * nx + c];
      k->qe[i * nx + r] = s;
      for (n = 0; n < (i + 1) * nu; n++) { /* x_i depends on v_0 .. v_i only (W3 causal) */
        double t = 0.0;
        for (c = 0; c < nx; c++) t += Q[(i * nx + r) * nx + c] * W3[((long)i * nx + c) * NU + n];
        qw[n] = t;
      }
    }
  for (n = 0; n < NU; n++) {
    double g = 0.0;
    for (j = (n / nu) * nx; j < Np * nx; j++) g += W3[(long)j * NU + n] * k->qe[j];
    if (k->has_ref) g -= k->Rref[n];
    gs[n] = Dv[n] * g / k->cs;
  }
  /* W' Q W stage by stage (stage i's rows reach v_0 .. v_i only), each entry's sum in the order of W's rows; a
   * stage's nx rows are added in one pass over H */
  memset(H, 0, sizeof(double) * NU * NU);
  for (i = 0; i < Np; i++) {
    int m = (i + 1) * nu;
    const double *w = W3 + (long)i * nx * NU, *qw = k->QW + (long)i * nx * NU;
    for (n = 0; n < m; n++) {
      double* hr = H + n * NU;
      for (c = 0; c < m; c++) {
        double h = hr[c];
        for (r = 0; r < nx; r++) h += w[r * NU + n] * qw[r * NU + c];
        hr[c] = h;
      }
    }
  }
  for (n = 0; n < NU * NU; n++) H[n] += R[n];
  for (n = 0; n < NU; n++)
    for (c = 0; c < NU; c++) Hs[n * NU + c] = Dv[n] * (0.5 * (H[n * NU + c] + H[c * NU + n])) * Dv[c] / k->cs;
  if (nr) { /* the state rows along the prediction (rows._state_rows, nonlinear map) */
    for (i = 0; i < Np; i++)
      for (c = 0; c < nc; c++) {
        int row = i * nc + c;
        double* rw = k->rows + (long)row * NU;
        double scale = 0.0, off = 0.0;
        const double* a = k->f[F_A] + c * nx;
        for (n = 0; n < NU; n++) rw[n] = 0.0;
        for (r = 0; r < nx; r++) {
          const double* w = W3 + ((long)i * nx + r) * NU;
          for (n = 0; n < (i + 1) * nu; n++) rw[n] += a[r] * w[n];
        }
        for (n = 0; n < NU; n++)
          if (fabs(rw[n] * Dv[n]) > scale) scale = fabs(rw[n] * Dv[n]);
        if (!(scale > 0.0)) scale = scale != scale ? scale : 1.0;
        rs[row] = 1.0 / scale;
        for (n = 0; n < NU; n++) k->As[(long)row * NU + n] = rw[n] * Dv[n] * rs[row];
        for (r = 0; r < nx; r++) off += k->fr[i * nx + r] * a[r];
        k->ls[row] = (k->f[F_LO][row] - off) * rs[row];
        k->us[row] = (k->f[F_HI][row] - off) * rs[row];
      }
    if (k->soft_state) { /* rows._soft_weights with the new scale */
      for (j = 0; j < k->ns; j++) {
        int row = k->soft[j];
        double s = rs[row] * k->f[F_WIDTH][row];
        k->q[j] = k->l1 / (2.0 * k->cs * s);
        k->h[j] = k->l2 / (k->cs * (s * s));
      }
      flatmpc_force_qp_penalty(k->fq, k->q, k->h);
    }
  }
  if (!nl_finite(gs, NU)) return FLATMPC_NL_NONFINITE;
  k->solves++;
  {
    double t0 = nl_now();
    int flag = flatmpc_force_qp_first(k->fq, k->f[F_X], k->fr, W3, PTR(NLS_nb(k) ? Dq : NULL), Vlin, gs, Hs,
                                      nr ? k->As : NULL, PTR(nr ? k->ls : NULL), PTR(nr ? k->us : NULL), k->xq);
    k->f[F_PROF][P_QP_SOLVE] += nl_now() - t0;
    return flag;
  }
}

static int linearized_qp(flatmpc_nl_step_t* k, const double* X, const double* W3, const double* Vlin,
                         const double* Dq) {
  double t0 = nl_now();
  int flag = linearized_qp_of(k, X, W3, Vlin, Dq);
  k->f[F_PROF][P_QP] += nl_now() - t0;
  k->f[F_CALLS][C_QP] += 1.0;
  return flag;
}

static int solved(int flag) { return flag == 1 || flag == 2; }

/* iterated._settled with its floor SETTLE_FLOOR max(Dv) */
#define SETTLE_FLOOR 1e-6
static int settled(const double* Vn, const double* Vo, const double* Dv, int NU, double tol) {
  int n;
  double moved = 0.0, big = 0.0, floor = 0.0;
  for (n = 0; n < NU; n++)
    if (Dv[n] > floor) floor = Dv[n];
  for (n = 0; n < NU; n++) {
    double d = fabs(Vn[n] - Vo[n]);
    if (d > moved || d != d) moved = d;
    if (fabs(Vn[n]) > big || Vn[n] != Vn[n]) big = fabs(Vn[n]);
  }
  return moved <= tol * (big + SETTLE_FLOOR * floor);
}

/* iterated._next_settles: whether the iteration after the QP step Vo -> Vn would settle, estimated from its
 * contraction (the samples' miss of their linearization X + W3 (Vn - Vo) over their move, per state, the largest)
 * times its move. X, W3: the samples along Vo and their Jacobian; Xn: the samples along Vn. */
static int next_settles(const double* X, const double* W3, const double* Xn, const double* Vo, const double* Vn,
                        const double* Dv, int Np, int nx, int NU, double tol) {
  double move[64], miss[64], ratio = 0.0;
  int i, j, n;
  for (j = 0; j < nx; j++) move[j] = miss[j] = 0.0;
  for (i = 0; i < Np; i++)
    for (j = 0; j < nx; j++) {
      const double* w = W3 + ((long)i * nx + j) * NU;
      double lin = 0.0, d = Xn[i * nx + j] - X[i * nx + j], e;
      for (n = 0; n < NU; n++) lin += w[n] * (Vn[n] - Vo[n]);
      e = fabs(d - lin);
      if (fabs(d) > move[j]) move[j] = fabs(d);
      if (e > miss[j] || e != e) miss[j] = e;
    }
  for (j = 0; j < nx; j++) {
    if (miss[j] != miss[j] || (move[j] == 0.0 && miss[j] > 0.0)) return 0;
    if (move[j] > 0.0 && miss[j] / move[j] > ratio) ratio = miss[j] / move[j];
  }
  return ratio == 0.0 || settled(Vn, Vo, Dv, NU, tol / ratio); /* the move within tol / contraction */
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif

#endif
