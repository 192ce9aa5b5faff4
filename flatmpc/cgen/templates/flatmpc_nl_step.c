/* flatmpc_nl_step: see flatmpc_nl_step.h. Mirrors controllers/mpc_df/iterated.py (iterate, _iterate_chain,
 * _iterate_sampled, _linearized_qp, _merit, _law_plan) and the rows of rows.py, term by term. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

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
int flatmpc_nl_umap(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_nl_umap_work(int*, int*, int*, int*);
int flatmpc_rows_alpha(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_rows_alpha_work(int*, int*, int*, int*);

/* The fields by id (flatmpc/cgen/nonlinear_step.py's FIELDS, in this order). */
enum {
  F_P, F_DV, F_Q3, F_RBAR, F_A, F_LO, F_HI, F_WIDTH, F_RSCALE, F_UMIN, F_UMAX, F_VMIN, F_VMAX, F_KZ, F_AD, F_BD,
  F_ZEQ, F_PHI, F_PSI, F_HOLDK, F_X, F_DBAR, F_DPRED, F_REFX, F_REFV, F_ZREF, F_PLAN, F_FLAGS, F_U, F_SCREEN,
  F_UOK, F_ULO, F_UHI, F_Z, F_GS, F_HS, F_XRES, F_STATUS, F_K, F_JX, F_JD, F_DRS, F_S, F_HEXPD, F_HEXPC, F_N
};

/* a decrease of the merit within rounding is none (iterated.MERIT_RTOL) */
#define MERIT_RTOL 1e-9
static const double BACKTRACK[7] = {1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625};

struct flatmpc_nl_step {
  int nx, nu, nb, n_p, Np, NU, nc, nr, nK, m, ns, L, n_hexp;
  int has_hold, sampled, has_ref, has_law, preview, soft_state;
  double lin_tol, hold_tol, cs, l1, l2;
  flatmpc_force_qp_t* fq;
  int* soft;
  double* f[F_N];
  int fn[F_N];
  const double** arg;
  double** res;
  int* iw;
  double* w;
  /* scratch */
  double *Jxl, *Jdl, *lu, *Dr, *D, *Dst, *Vlin, *V0, *Vlaw, *Vc, *Vs, *Vqp, *Vtry, *Vnew, *base, *Zl, *X, *S3, *Dr3,
      *cas1, *cas2, *cas3, *W3, *fr, *e, *qe, *QW, *H, *rows, *As, *ls, *us, *xq, *Xt, *Xb, *Ab,
      *Bb, *st, *U, *q, *h, *dummy, *zi, *hK, *hKd, *hAd, *hBd, *hE1, *hE2, *hEb, *hnorm;
  int law_state; /* 0 not computed, 1 a plan, -1 none */
  int have_c, flag_c, have_s, flag_s, solves;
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

void flatmpc_nl_step_free(flatmpc_nl_step_t* k) {
  int i;
  if (!k) return;
  if (k->fq) flatmpc_force_qp_free(k->fq);
  for (i = 0; i < k->n_mem; i++) free(k->mem[i]);
  free(k);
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

flatmpc_nl_step_t* flatmpc_nl_step_new(int nx, int nu, int nb, int n_p, int Np, int nc, int nK, int ns,
                                       const int* soft, int L, double lin_tol, double hold_tol, double cost_scale,
                                       double l1, double l2, int opts, int n_hexp, flatmpc_force_qp_t* force) {
  int ok = 1, sa = 5, sr = 6, si = 0, sw = 0, i, NU = Np * nu, nr = Np * nc, m = nr + nK * nu;
  long big = (long)Np * nx * NU;
  flatmpc_nl_step_t* k = calloc(1, sizeof(flatmpc_nl_step_t));
  int n[F_N];
  if (!k) return NULL;
  k->nx = nx; k->nu = nu; k->nb = nb; k->n_p = n_p; k->Np = Np; k->NU = NU; k->nc = nc; k->nr = nr;
  k->nK = nK; k->m = m; k->ns = ns; k->L = L; k->lin_tol = lin_tol; k->hold_tol = hold_tol; k->cs = cost_scale;
  k->l1 = l1; k->l2 = l2; k->fq = force; k->n_hexp = n_hexp;
  k->has_hold = (opts & 1) != 0; k->sampled = (opts & 2) != 0; k->has_ref = (opts & 4) != 0;
  k->has_law = (opts & 8) != 0; k->preview = (opts & 16) != 0; k->soft_state = (opts & 32) != 0;
  n[F_P] = n_p; n[F_DV] = NU; n[F_Q3] = Np * nx * nx; n[F_RBAR] = NU * NU; n[F_A] = nc * nx; n[F_LO] = nr;
  n[F_HI] = nr; n[F_WIDTH] = m; n[F_RSCALE] = m; n[F_UMIN] = nu; n[F_UMAX] = nu; n[F_VMIN] = nu; n[F_VMAX] = nu;
  n[F_KZ] = nu * nx; n[F_AD] = nx * nx; n[F_BD] = nx * nu; n[F_ZEQ] = nx; n[F_PHI] = Np * nx * nx;
  n[F_PSI] = (int)big; n[F_HOLDK] = Np * nu * nx; n[F_X] = nx; n[F_DBAR] = nb; n[F_DPRED] = Np * nb;
  n[F_REFX] = Np * nx; n[F_REFV] = NU; n[F_ZREF] = Np * nx; n[F_PLAN] = NU; n[F_FLAGS] = 2; n[F_U] = nu;
  n[F_SCREEN] = 1; n[F_UOK] = 1; n[F_ULO] = nu; n[F_UHI] = nu; n[F_Z] = nx; n[F_GS] = NU; n[F_HS] = NU * NU;
  n[F_XRES] = NU; n[F_STATUS] = 4; n[F_K] = Np * nu * nx; n[F_JX] = Np * nu * nx; n[F_JD] = Np * nu * nb;
  n[F_DRS] = Np * nx * nb; n[F_S] = nx * nx; n[F_HEXPD] = n_hexp; n[F_HEXPC] = 3;
  for (i = 0; i < F_N; i++) {
    k->f[i] = nl_alloc(k, n[i], sizeof(double), &ok);
    k->fn[i] = n[i];
  }
  sizes(k, flatmpc_nl_lin_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_ff_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_holdjac_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_acc_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_hexp_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_accx_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_umap_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_rows_alpha_work, &sa, &sr, &si, &sw);
  k->arg = nl_alloc(k, sa, sizeof(double*), &ok);
  k->res = nl_alloc(k, sr, sizeof(double*), &ok);
  k->iw = nl_alloc(k, si, sizeof(int), &ok);
  k->w = nl_alloc(k, sw, sizeof(double), &ok);
  k->soft = nl_alloc(k, ns, sizeof(int), &ok);
  k->Jxl = nl_alloc(k, nx * nx, sizeof(double), &ok);
  k->Jdl = nl_alloc(k, nx * nb, sizeof(double), &ok);
  k->lu = nl_alloc(k, nx * nx, sizeof(double), &ok);
  k->Dr = nl_alloc(k, nx * nb, sizeof(double), &ok);
  k->D = nl_alloc(k, Np * nb, sizeof(double), &ok);
  k->Dst = nl_alloc(k, Np * nb, sizeof(double), &ok);
  k->Vlin = nl_alloc(k, NU, sizeof(double), &ok);
  k->V0 = nl_alloc(k, NU, sizeof(double), &ok);
  k->Vlaw = nl_alloc(k, NU, sizeof(double), &ok);
  k->Vc = nl_alloc(k, NU, sizeof(double), &ok);
  k->Vs = nl_alloc(k, NU, sizeof(double), &ok);
  k->Vqp = nl_alloc(k, NU, sizeof(double), &ok);
  k->Vtry = nl_alloc(k, NU, sizeof(double), &ok);
  k->Vnew = nl_alloc(k, NU, sizeof(double), &ok);
  k->base = nl_alloc(k, Np * nx, sizeof(double), &ok);
  k->Zl = nl_alloc(k, Np * nx, sizeof(double), &ok);
  k->X = nl_alloc(k, Np * nx, sizeof(double), &ok);
  k->S3 = nl_alloc(k, Np * nx * nx, sizeof(double), &ok);
  k->Dr3 = nl_alloc(k, Np * nx * nb, sizeof(double), &ok);
  k->cas1 = nl_alloc(k, Np * nx * nx, sizeof(double), &ok);
  k->cas2 = nl_alloc(k, Np * nx * (nb > nx ? nb : nx), sizeof(double), &ok);
  k->cas3 = nl_alloc(k, Np * nu * (nx > nb ? nx : nb), sizeof(double), &ok);
  k->W3 = nl_alloc(k, big, sizeof(double), &ok);
  k->fr = nl_alloc(k, Np * nx, sizeof(double), &ok);
  k->e = nl_alloc(k, Np * nx, sizeof(double), &ok);
  k->qe = nl_alloc(k, Np * nx, sizeof(double), &ok);
  k->QW = nl_alloc(k, big, sizeof(double), &ok);
  k->H = nl_alloc(k, NU * NU, sizeof(double), &ok);
  k->rows = nl_alloc(k, (long)nr * NU, sizeof(double), &ok);
  k->As = nl_alloc(k, (long)nr * NU, sizeof(double), &ok);
  k->ls = nl_alloc(k, nr, sizeof(double), &ok);
  k->us = nl_alloc(k, nr, sizeof(double), &ok);
  k->xq = nl_alloc(k, NU, sizeof(double), &ok);
  k->Xt = nl_alloc(k, Np * nx, sizeof(double), &ok);
  k->Xb = nl_alloc(k, Np * nx, sizeof(double), &ok);
  k->Ab = nl_alloc(k, Np * nx * nx, sizeof(double), &ok);
  k->Bb = nl_alloc(k, Np * nx * nu, sizeof(double), &ok);
  k->st = nl_alloc(k, Np * nx, sizeof(double), &ok);
  k->U = nl_alloc(k, NU, sizeof(double), &ok);
  k->q = nl_alloc(k, ns, sizeof(double), &ok);
  k->h = nl_alloc(k, ns, sizeof(double), &ok);
  k->dummy = nl_alloc(k, 4, sizeof(double), &ok);
  k->zi = nl_alloc(k, 2 * nx, sizeof(double), &ok);
  k->hK = nl_alloc(k, Np * nu * nx, sizeof(double), &ok);
  k->hKd = nl_alloc(k, Np * nu * nb, sizeof(double), &ok);
  k->hAd = nl_alloc(k, Np * nx * nx, sizeof(double), &ok);
  k->hBd = nl_alloc(k, Np * nx * nu, sizeof(double), &ok);
  k->hE1 = nl_alloc(k, Np * nx * nb, sizeof(double), &ok);
  k->hE2 = nl_alloc(k, Np * nx * nb, sizeof(double), &ok);
  k->hEb = nl_alloc(k, (long)Np * n_hexp * n_hexp, sizeof(double), &ok);
  k->hnorm = nl_alloc(k, 1, sizeof(double), &ok);
  if (!ok || !force) {
    flatmpc_nl_step_free(k);
    return NULL;
  }
  if (ns) memcpy(k->soft, soft, sizeof(int) * ns);
  return k;
}

double* flatmpc_nl_step_field(flatmpc_nl_step_t* k, int id, int* n) {
  if (id < 0 || id >= F_N) {
    *n = 0;
    return NULL;
  }
  *n = k->fn[id];
  return k->f[id];
}

void flatmpc_nl_step_cold(flatmpc_nl_step_t* k) { flatmpc_force_qp_cold(k->fq); }

void flatmpc_nl_step_rows(const flatmpc_nl_step_t* k, double* A, double* l, double* u, double* scale) {
  flatmpc_force_qp_rows(k->fq, A, l, u, scale);
}

#define PTR(a) ((a) ? (a) : k->dummy)

/* S = Jx^-1 (LU with partial pivoting, as LAPACK's gesv on the identity); NaN where singular. */
static void inverse(flatmpc_nl_step_t* k, const double* Jcm, double* S) {
  int n = k->nx, i, j, c, piv[64];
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
  int nu = k->nu, NU = k->NU;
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
  int i, r, c, n, a, nx = k->nx, nb = k->nb, Np = k->Np, NU = k->NU;
  const double* Psi = k->f[F_PSI];
  const double* p = PTR(k->n_p ? k->f[F_P] : NULL);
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
}

static void chain_base(flatmpc_nl_step_t* k) {
  int i, r, c, nx = k->nx;
  const double *Phi = k->f[F_PHI], *z = k->f[F_Z];
  for (i = 0; i < k->Np; i++)
    for (r = 0; r < nx; r++) {
      double s = 0.0;
      for (c = 0; c < nx; c++) s += Phi[(i * nx + r) * nx + c] * z[c];
      k->base[i * nx + r] = s;
    }
}

/* The flat chain's LQR law rolled out from z (iterated._law_plan), cached for the step. */
static int law_plan(flatmpc_nl_step_t* k) {
  int i, a, j, nu = k->nu, nx = k->nx;
  double *zi = k->zi, *zn = k->zi + nx, *V = k->Vlaw;
  const double *K = k->f[F_KZ], *Ad = k->f[F_AD], *Bd = k->f[F_BD];
  if (k->law_state) return k->law_state > 0;
  if (!k->has_law) {
    k->law_state = -1;
    return 0;
  }
  memcpy(zi, k->f[F_Z], sizeof(double) * nx);
  for (i = 0; i < k->Np; i++) {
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
  k->law_state = nl_finite(V, k->NU) ? 1 : -1;
  return k->law_state > 0;
}

/* The plant's samples along V from x, one sample at a time: X (Np, nx) into Xo, and (Wo not NULL) their
 * Jacobian W3 = dX/dV into Wo (condensing.varying_prediction of the samples' A_i, B_i). */
static void sample(flatmpc_nl_step_t* k, const double* V, double* Xo, double* Wo) {
  int i, r, c, n, nx = k->nx, nu = k->nu, NU = k->NU, nb = k->nb;
  const double* p = PTR(k->n_p ? k->f[F_P] : NULL);
  for (i = 0; i < k->Np; i++) {
    const double* xi = i ? Xo + (i - 1) * nx : k->f[F_X];
    const double* Di = PTR(nb ? k->Dst + i * nb : NULL);
    if (Wo) cas(k, flatmpc_nl_acc, xi, V + i * nu, Di, p, Xo + i * nx, k->Ab + (long)nx * nx * i, k->Bb + (long)nx * nu * i);
    else cas(k, flatmpc_nl_accx, xi, V + i * nu, Di, p, Xo + i * nx, NULL, NULL);
  }
  if (!Wo) return;
  for (i = 0; i < k->Np; i++) { /* W_i = A_i W_{i-1}, + B_i on stage i */
    const double* A = k->Ab + (long)nx * nx * i;
    const double* B = k->Bb + (long)nx * nu * i;
    for (r = 0; r < nx; r++) {
      double* wr = Wo + ((long)i * nx + r) * NU;
      for (n = 0; n < NU; n++) {
        double s = 0.0;
        if (i)
          for (c = 0; c < nx; c++) s += A[r + nx * c] * Wo[((long)(i - 1) * nx + c) * NU + n];
        wr[n] = s;
      }
      for (c = 0; c < nu; c++) wr[i * nu + c] += B[r + nx * c];
    }
  }
}

/* The merit (iterated._merit) of the samples X of the plan V. */
static double merit(flatmpc_nl_step_t* k, const double* X, const double* V) {
  int i, r, c, n, nx = k->nx, nu = k->nu, NU = k->NU, Np = k->Np, nr = k->nr, nc = k->nc;
  const double *Q = k->f[F_Q3], *R = k->f[F_RBAR], *refX = k->f[F_REFX], *W = k->f[F_WIDTH];
  double J = 0.0, vr = 0.0, s1 = 0.0, s2 = 0.0;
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
    for (n = 0; n < NU; n++) {
      double s = 0.0;
      for (c = 0; c < NU; c++) s += R[n * NU + c] * k->f[F_REFV][c];
      t += V[n] * s;
    }
    J -= 2.0 * t;
  }
  if (!nr && !k->nK) return J;
  for (i = 0; i < Np; i++)
    for (c = 0; c < nc; c++) {
      double rv = 0.0, ex;
      for (r = 0; r < nx; r++) rv += X[i * nx + r] * k->f[F_A][c * nx + r];
      ex = pmax(pmax(rv - k->f[F_HI][i * nc + c], k->f[F_LO][i * nc + c] - rv), 0.0) / W[i * nc + c];
      s1 += ex;
      s2 += ex * ex;
    }
  if (k->nK) {
    memcpy(k->st, k->f[F_X], sizeof(double) * nx);
    memcpy(k->st + nx, X, sizeof(double) * (Np - 1) * nx);
    cas(k, flatmpc_rows_alpha, k->st, V, PTR(k->nb ? k->Dst : NULL), PTR(k->n_p ? k->f[F_P] : NULL), k->U,
        k->cas1, k->cas2);
    for (i = 0; i < k->nK * nu; i++) {
      double ex = pmax(pmax(k->U[i] - k->f[F_UMAX][i % nu], k->f[F_UMIN][i % nu] - k->U[i]), 0.0) / W[nr + i];
      s1 += ex;
      s2 += ex * ex;
    }
  }
  return J + (k->l1 * s1 + k->l2 * s2);
}

/* One QP on x_i = X_i + W3_i (V - Vlin) (iterated._linearized_qp): returns DAQP's flag, or NONFINITE. */
static int linearized_qp(flatmpc_nl_step_t* k, const double* X, const double* W3, const double* Vlin) {
  int i, r, c, n, j, nx = k->nx, NU = k->NU, Np = k->Np, nr = k->nr, nc = k->nc;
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
      for (n = 0; n < NU; n++) qw[n] = 0.0;
      for (c = 0; c < nx; c++) {
        double qc = Q[(i * nx + r) * nx + c];
        const double* w = W3 + ((long)i * nx + c) * NU;
        for (n = 0; n < NU; n++) qw[n] += qc * w[n];
      }
    }
  for (n = 0; n < NU; n++) {
    double g = 0.0;
    for (j = 0; j < Np * nx; j++) g += W3[(long)j * NU + n] * k->qe[j];
    if (k->has_ref) {
      double s = 0.0;
      for (c = 0; c < NU; c++) s += R[n * NU + c] * k->f[F_REFV][c];
      g -= s;
    }
    gs[n] = Dv[n] * g / k->cs;
  }
  for (n = 0; n < NU; n++)
    for (c = 0; c < NU; c++) {
      double s = 0.0;
      for (j = 0; j < Np * nx; j++) s += W3[(long)j * NU + n] * k->QW[(long)j * NU + c];
      H[n * NU + c] = s + R[n * NU + c];
    }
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
          for (n = 0; n < NU; n++) rw[n] += a[r] * w[n];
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
  return flatmpc_force_qp_first(k->fq, k->f[F_X], k->fr, W3, PTR(k->nb ? k->Dst : NULL), Vlin, gs, Hs,
                                nr ? k->As : NULL, PTR(nr ? k->ls : NULL), PTR(nr ? k->us : NULL), k->xq);
}

static int solved(int flag) { return flag == 1 || flag == 2; }

/* iterated._settled with its floor SETTLE_FLOOR max(Dv) */
#define SETTLE_FLOOR 1e-9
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

/* The chain's iterations from Vlin (iterated._iterate_chain, after the feedback's test). */
static void chain_iterations(flatmpc_nl_step_t* k) {
  int it, n, i, r, c, NU = k->NU, nx = k->nx;
  const double* Dv = k->f[F_DV];
  k->have_c = 0;
  for (it = 0; it < k->L; it++) {
    int flag;
    if (it) plan_lin(k, k->Vlin);
    if (!nl_finite(k->X, k->Np * nx) || !nl_finite(k->S3, k->Np * nx * nx)) break;
    for (i = 0; i < k->Np; i++) /* W3 = S_i Psi_i */
      for (r = 0; r < nx; r++) {
        double* w = k->W3 + ((long)i * nx + r) * NU;
        for (n = 0; n < NU; n++) w[n] = 0.0;
        for (c = 0; c < nx; c++) {
          double s = k->S3[(i * nx + r) * nx + c];
          const double* p = k->f[F_PSI] + ((long)i * nx + c) * NU;
          for (n = 0; n < NU; n++) w[n] += s * p[n];
        }
      }
    flag = linearized_qp(k, k->X, k->W3, k->Vlin);
    if (flag == FLATMPC_NL_NONFINITE) break;
    if (!solved(flag)) {
      if (!k->have_c) {
        k->have_c = 1;
        k->flag_c = flag;
        memcpy(k->Vc, k->xq, sizeof(double) * NU);
      }
      break;
    }
    k->have_c = 1;
    k->flag_c = flag;
    memcpy(k->Vc, k->xq, sizeof(double) * NU);
    for (n = 0; n < NU; n++) k->Vnew[n] = Dv[n] * k->xq[n];
    {
      int done = settled(k->Vnew, k->Vlin, Dv, NU, k->lin_tol);
      memcpy(k->Vlin, k->Vnew, sizeof(double) * NU);
      if (done) break;
    }
  }
}

/* The iterations on the plant's samples from Vlin (iterated._iterate_sampled). */
static void sampled_iterations(flatmpc_nl_step_t* k, int must_step) {
  int it, j, n, NU = k->NU, nX = k->Np * k->nx;
  long nW = (long)nX * NU;
  const double* Dv = k->f[F_DV];
  k->have_s = 0;
  sample(k, k->Vlin, k->X, k->W3);
  if (!(nl_finite(k->X, nX) && nl_finite(k->W3, nW)) && law_plan(k)) {
    memcpy(k->Vlin, k->Vlaw, sizeof(double) * NU);
    sample(k, k->Vlin, k->X, k->W3);
  }
  for (it = 0; it < k->L; it++) {
    int flag, taken = 0, lowest = 0;
    double m0, m_low = INFINITY, a_low = 1.0;
    if (!(nl_finite(k->X, nX) && nl_finite(k->W3, nW))) break;
    flag = linearized_qp(k, k->X, k->W3, k->Vlin);
    if (flag == FLATMPC_NL_NONFINITE) break;
    if (!solved(flag)) {
      if (!k->have_s) {
        k->have_s = 1;
        k->flag_s = flag;
        memcpy(k->Vs, k->xq, sizeof(double) * NU);
      }
      break;
    }
    for (n = 0; n < NU; n++) k->Vqp[n] = Dv[n] * k->xq[n];
    m0 = lowered(merit(k, k->X, k->Vlin));
    for (j = 0; j < 7; j++) {
      double a = BACKTRACK[j], mt;
      for (n = 0; n < NU; n++) k->Vtry[n] = a != 1.0 ? k->Vlin[n] + a * (k->Vqp[n] - k->Vlin[n]) : k->Vqp[n];
      sample(k, k->Vtry, k->Xt, NULL);
      mt = nl_finite(k->Xt, nX) ? merit(k, k->Xt, k->Vtry) : INFINITY;
      if (mt < m0) {
        taken = 1;
        memcpy(k->Vnew, k->Vtry, sizeof(double) * NU);
        break;
      }
      if (mt < m_low) {
        lowest = 1;
        m_low = mt;
        a_low = a;
      }
    }
    if (!taken && !k->have_s && must_step && lowest) {
      double a = a_low;
      taken = 1;
      for (n = 0; n < NU; n++) k->Vnew[n] = a != 1.0 ? k->Vlin[n] + a * (k->Vqp[n] - k->Vlin[n]) : k->Vqp[n];
    }
    if (!taken) break;
    sample(k, k->Vnew, k->X, k->W3); /* the taken plan's samples and their Jacobian */
    k->have_s = 1;
    k->flag_s = flag;
    for (n = 0; n < NU; n++) k->Vs[n] = k->Vnew[n] / Dv[n];
    {
      int done = settled(k->Vnew, k->Vlin, Dv, NU, k->lin_tol);
      memcpy(k->Vlin, k->Vnew, sizeof(double) * NU);
      if (done) break;
    }
  }
}

/* The rest of the step after the feedback's test (iterate), the plan and u. */
static int rest(flatmpc_nl_step_t* k) {
  int n, jj, start = -1, NU = k->NU, nu = k->nu, flag;
  double m_start = INFINITY, *status = k->f[F_STATUS];
  const double *Dv = k->f[F_DV], *xr = NULL;
  chain_iterations(k);
  if (k->sampled) {
    int chain_ok = k->have_c && solved(k->flag_c);
    for (jj = 0; jj < 3; jj++) { /* the chain's plan first (iterated.iterate) */
      int j = jj == 0 ? 1 : (jj == 1 ? 0 : 2);
      const double* V = j == 0 ? k->V0 : (j == 1 ? k->Vnew : k->Vlaw);
      double mj;
      if (j == 1) {
        if (!chain_ok) continue;
        for (n = 0; n < NU; n++) k->Vnew[n] = Dv[n] * k->Vc[n];
      }
      if (j == 2 && !law_plan(k)) continue;
      sample(k, V, k->Xb, NULL);
      mj = nl_finite(k->Xb, k->Np * k->nx) ? merit(k, k->Xb, V) : INFINITY;
      if (start < 0 || mj < lowered(m_start)) {
        start = j;
        m_start = mj;
      }
    }
    if (start == 0) memcpy(k->Vlin, k->V0, sizeof(double) * NU);
    else if (start == 1)
      for (n = 0; n < NU; n++) k->Vlin[n] = Dv[n] * k->Vc[n];
    else memcpy(k->Vlin, k->Vlaw, sizeof(double) * NU);
    sampled_iterations(k, start != 1);
  }
  if (k->sampled && k->have_s && solved(k->flag_s)) {
    flag = k->flag_s;
    xr = k->Vs;
  } else if (k->have_c) {
    flag = k->flag_c;
    xr = k->Vc;
  } else {
    flag = FLATMPC_NL_NONFINITE;
  }
  if (xr) memcpy(k->f[F_XRES], xr, sizeof(double) * NU);
  status[0] = flag;
  status[1] = k->solves;
  status[2] = FLATMPC_NL_DONE;
  if (solved(flag)) {
    double* u = k->f[F_U];
    int ok = 1, a;
    for (n = 0; n < NU; n++) k->f[F_PLAN][n] = Dv[n] * xr[n];
    k->f[F_FLAGS][0] = 1.0;
    cas(k, flatmpc_nl_umap, k->f[F_X], k->f[F_PLAN], PTR(k->nb ? k->f[F_DBAR] : NULL),
        PTR(k->n_p ? k->f[F_P] : NULL), u, k->f[F_SCREEN], NULL);
    for (a = 0; a < nu; a++) ok &= (u[a] - u[a] == 0.0) && u[a] >= k->f[F_ULO][a] && u[a] <= k->f[F_UHI][a];
    k->f[F_UOK][0] = ok;
  }
  return FLATMPC_NL_DONE;
}

/* The chain re-discretized along the plan for the moved feedback K (prediction._stage_feedback with
 * hold_expm.HoldExponential.discretize's generated call, then condensing.varying_prediction): 1 done
 * (fields Phi, Psi), 0 not finite (the last prediction kept), -1 beyond the generated squarings (the
 * caller's own discretize, with its extra squarings). */
static int rediscretize(flatmpc_nl_step_t* k) {
  int i, a, b, r, c, n, nx = k->nx, nu = k->nu, nb = k->nb, Np = k->Np, NU = k->NU;
  const double *K = k->f[F_K], *Jx = k->f[F_JX], *Jd = k->f[F_JD], *Drs = k->f[F_DRS], *hc = k->f[F_HEXPC];
  double *Phi = k->f[F_PHI], *Psi = k->f[F_PSI];
  for (i = 0; i < Np; i++)
    for (a = 0; a < nu; a++) {
      for (c = 0; c < nx; c++) k->hK[a + nu * (i * nx + c)] = K[(i * nu + a) * nx + c];
      for (b = 0; b < nb; b++) {
        double s = 0.0;
        for (r = 0; r < nx; r++) s += Jx[(i * nu + a) * nx + r] * Drs[(i * nx + r) * nb + b];
        k->hKd[a + nu * (i * nb + b)] = s + Jd[(i * nu + a) * nb + b];
      }
    }
  k->arg[0] = k->hK; k->arg[1] = PTR(nb ? k->hKd : NULL); k->arg[2] = hc; k->arg[3] = hc + 1;
  k->arg[4] = k->f[F_HEXPD];
  k->res[0] = k->hAd; k->res[1] = k->hBd; k->res[2] = PTR(nb ? k->hE1 : NULL); k->res[3] = PTR(nb ? k->hE2 : NULL);
  k->res[4] = k->hEb; k->res[5] = k->hnorm;
  flatmpc_nl_hexp(k->arg, k->res, k->iw, k->w, 0);
  if (k->hnorm[0] - k->hnorm[0] == 0.0 && k->hnorm[0] > hc[2]) return -1;
  if (!nl_finite(k->hAd, Np * nx * nx) || !nl_finite(k->hBd, Np * nx * nu)) return 0;
  for (i = 0; i < Np; i++) { /* Phi_i = Ad_i Phi_{i-1}; Psi_i = Ad_i Psi_{i-1}, + Bd_i on stage i */
    const double* Ad = k->hAd + (long)nx * nx * i; /* column-major: (r, c) at r + nx c */
    for (r = 0; r < nx; r++) {
      for (c = 0; c < nx; c++) {
        double s = 0.0;
        if (i)
          for (n = 0; n < nx; n++) s += Ad[r + nx * n] * Phi[((i - 1) * nx + n) * nx + c];
        else s = Ad[r + nx * c];
        k->lu[r * nx + c] = s;
      }
      for (n = 0; n < NU; n++) {
        double s = 0.0;
        if (i)
          for (c = 0; c < nx; c++) s += Ad[r + nx * c] * Psi[((long)(i - 1) * nx + c) * NU + n];
        k->W3[(long)r * NU + n] = s;
      }
    }
    memcpy(Phi + i * nx * nx, k->lu, sizeof(double) * nx * nx);
    memcpy(Psi + (long)i * nx * NU, k->W3, sizeof(double) * nx * NU);
    for (r = 0; r < nx; r++)
      for (b = 0; b < nu; b++) Psi[((long)i * nx + r) * NU + i * nu + b] += k->hBd[r + nx * (i * nu + b)];
  }
  return 1;
}

int flatmpc_nl_step_begin(flatmpc_nl_step_t* k) {
  int i, r, c, a, b, nx = k->nx, nb = k->nb, nu = k->nu, Np = k->Np;
  double *S = k->f[F_S], *z = k->f[F_Z], *status = k->f[F_STATUS];
  k->solves = 0;
  k->law_state = 0;
  k->have_c = k->have_s = 0;
  status[0] = FLATMPC_NL_NONFINITE;
  status[1] = 0;
  status[2] = FLATMPC_NL_DONE;
  status[3] = 0;
  cas(k, flatmpc_nl_lin, k->f[F_X], PTR(nb ? k->f[F_DBAR] : NULL), PTR(k->n_p ? k->f[F_P] : NULL), NULL, z, k->Jxl,
      PTR(nb ? k->Jdl : NULL));
  inverse(k, k->Jxl, S);
  for (r = 0; r < nx; r++) /* Dr = -S Jd */
    for (c = 0; c < nb; c++) {
      double s = 0.0;
      for (a = 0; a < nx; a++) s += S[r * nx + a] * k->Jdl[a + nx * c];
      k->Dr[r * nb + c] = -s;
    }
  if (!nl_finite(z, nx)) return FLATMPC_NL_DONE;
  for (i = 0; i < Np; i++) /* dbar over the horizon, and at the stage starts */
    for (b = 0; b < nb; b++) {
      k->D[i * nb + b] = k->preview ? k->f[F_DPRED][i * nb + b] : k->f[F_DBAR][b];
      k->Dst[i * nb + b] = i ? k->D[(i - 1) * nb + b] : k->f[F_DBAR][b];
    }
  if (k->f[F_FLAGS][0]) shifted_plan(k, k->Vlin);
  else if (k->has_ref) memcpy(k->Vlin, k->f[F_REFV], sizeof(double) * k->NU);
  else memset(k->Vlin, 0, sizeof(double) * k->NU);
  memcpy(k->V0, k->Vlin, sizeof(double) * k->NU);
  chain_base(k);
  plan_lin(k, k->Vlin);
  if (!(nl_finite(k->X, Np * nx) && nl_finite(k->S3, Np * nx * nx)) && law_plan(k)) {
    memcpy(k->Vlin, k->Vlaw, sizeof(double) * k->NU);
    plan_lin(k, k->Vlin);
  }
  if (k->has_hold && nl_finite(k->X, Np * nx) && nl_finite(k->S3, Np * nx * nx)) {
    double *K = k->f[F_K], *Jx = k->f[F_JX], *Jd = k->f[F_JD], *Drs = k->f[F_DRS], *old = k->f[F_HOLDK];
    double ref[64], big = 0.0, moved = 0.0;
    memcpy(k->st, k->f[F_X], sizeof(double) * nx);
    memcpy(k->st + nx, k->X, sizeof(double) * (Np - 1) * nx);
    cas(k, flatmpc_nl_holdjac, k->st, k->Vlin, PTR(nb ? k->Dst : NULL), PTR(k->n_p ? k->f[F_P] : NULL), k->U,
        k->cas3, PTR(nb ? k->cas2 : NULL));
    for (i = 0; i < Np; i++) {
      const double* Si = i ? k->S3 + (i - 1) * nx * nx : S;
      for (a = 0; a < nu; a++) {
        for (r = 0; r < nx; r++) Jx[(i * nu + a) * nx + r] = k->cas3[a + nu * r + nu * nx * i];
        for (b = 0; b < nb; b++) Jd[(i * nu + a) * nb + b] = k->cas2[a + nu * b + nu * nb * i];
        for (c = 0; c < nx; c++) {
          double s = 0.0;
          for (r = 0; r < nx; r++) s += Jx[(i * nu + a) * nx + r] * Si[r * nx + c];
          K[(i * nu + a) * nx + c] = s;
        }
      }
      for (r = 0; r < nx; r++)
        for (b = 0; b < nb; b++) Drs[(i * nx + r) * nb + b] = i ? k->Dr3[((i - 1) * nx + r) * nb + b] : k->Dr[r * nb + b];
    }
    if (nl_finite(K, Np * nu * nx)) { /* prediction._moved against the last step's K shifted as the plan */
      for (c = 0; c < nx; c++) {
        ref[c] = 0.0;
        for (i = 0; i < Np; i++)
          for (a = 0; a < nu; a++) {
            double o = fabs(old[((i + 1 < Np ? i + 1 : Np - 1) * nu + a) * nx + c]);
            if (o > ref[c]) ref[c] = o;
          }
        if (ref[c] > big) big = ref[c];
      }
      for (c = 0; c < nx; c++) {
        double lo = 1e-12 * big + 1e-300;
        if (ref[c] < lo) ref[c] = lo;
      }
      for (i = 0; i < Np; i++)
        for (a = 0; a < nu; a++)
          for (c = 0; c < nx; c++) {
            double o = old[((i + 1 < Np ? i + 1 : Np - 1) * nu + a) * nx + c];
            double d = fabs(K[(i * nu + a) * nx + c] - o) / ref[c];
            if (d > moved || d != d) moved = d;
          }
      if (moved > k->hold_tol) {
        int h = rediscretize(k);
        if (h < 0) {
          status[2] = FLATMPC_NL_NEED_HOLD;
          return FLATMPC_NL_NEED_HOLD;
        }
        if (h) {
          status[3] += 1;
          return flatmpc_nl_step_finish(k, 1);
        }
      }
    }
  }
  return rest(k);
}

int flatmpc_nl_step_finish(flatmpc_nl_step_t* k, int accepted) {
  if (accepted) {
    memcpy(k->f[F_HOLDK], k->f[F_K], sizeof(double) * k->Np * k->nu * k->nx);
    chain_base(k);
    plan_lin(k, k->Vlin);
  }
  return rest(k);
}
