/* flatmpc_force_qp: see flatmpc_force_qp.h. Mirrors rows._force_rows and rows._relinearize of the
 * Python step (linear algebra in the same order of the same terms). */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "flatmpc_force_qp.h"

/* the generated input map (defined earlier in the unit), declared before the -O2 region: a declaration inside
 * it would carry the region's optimization attribute that the definition does not have (GCC warns) */
int flatmpc_rows_alpha(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_rows_alpha_work(int* sz_arg, int* sz_res, int* sz_iw, int* sz_w);

/* GCC: this file at -O2 with its loops vectorized, whatever the flags of the library it is part of (a large one
 * is built at -O1 for its generated functions); the rest of the translation unit keeps its flags */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("O2", "tree-loop-vectorize")
#endif

struct flatmpc_force_qp {
  int nx, nu, nb, Np, NU, nK, nr, m;
  double relin_tol, primal_tol;
  int exact_skip; /* 1: a re-solve whose point is known (fqp_rows_inactive, fqp_inputs_within_limits) is skipped */
  int unc_first;  /* 1: a solve whose unconstrained minimizer is strictly inside every bound returns it (fqp_unc) */
  int lh_ok;      /* 1: Lh is the Cholesky factor of qH */
  long n_unc;    /* the solves fqp_unc decided since the construction */
  int pend_mask, pend_row0; /* DAQP's updates the solves returned by fqp_unc left for its next call */
  /* the ends of the nonzero columns: W3's rows (the prediction is causal: x_{i+1}'s row block (i, .) depends on
   * the plan's first (i + 1) nu entries only) and A's (the state rows as given, an actuator row of stage i:
   * W3_{i-1} and stage i's own columns) */
  int *w3_hi, *a_hi;
  double *Lh, *Ldi, *xu, *au; /* qH = Lh Lh' (NU x NU, row-major, lower), 1 / its diagonal, the unconstrained
                               * minimizer, A xu (m) */
  double *umin, *umax, *Dv, *fscale, *p;
  double *xlo, *xhi; /* the maps' box (flatmpc_force_qp_box), NULL: none */
  double *X, *V, *D, *U, *Jx, *Jv;     /* the generated function's inputs and outputs */
  const double** arg;
  double** res;
  int* iw;
  double* w;
  double *x0, *Xfree, *Vlin, *rows, *base, *ax, *A, *l, *u, *xq, *sq, *sh, *rscale;
  const double* W3; /* the caller's, from the first solve to the re-linearization (header) */
  /* A: the rows, state rows first, also DAQP's (the solver reads them in place) */
  int *soft;
  flatmpc_softqp_t qp;
  double *qH, *qf, *qbu, *qbl, *qw, *qrho, *qlam;
  int* qsense;
};

static void* fqp_alloc(size_t n, size_t size, int* ok) {
  void* p = calloc(n > 0 ? n : 1, size);
  if (!p) *ok = 0;
  return p;
}

void flatmpc_force_qp_free(flatmpc_force_qp_t* k) {
  void** ptrs[] = {(void**)&k->umin, (void**)&k->umax, (void**)&k->Dv, (void**)&k->fscale, (void**)&k->p,
                   (void**)&k->X, (void**)&k->V, (void**)&k->D, (void**)&k->U, (void**)&k->Jx, (void**)&k->Jv,
                   (void**)&k->arg, (void**)&k->res, (void**)&k->iw, (void**)&k->w, (void**)&k->Xfree,
                   (void**)&k->Vlin, (void**)&k->rows, (void**)&k->base, (void**)&k->ax,
                   (void**)&k->A, (void**)&k->l, (void**)&k->u, (void**)&k->x0, (void**)&k->xq, (void**)&k->sq,
                   (void**)&k->sh, (void**)&k->rscale, (void**)&k->soft, (void**)&k->qH, (void**)&k->qf,
                   (void**)&k->qbu, (void**)&k->qbl, (void**)&k->qw, (void**)&k->qrho,
                   (void**)&k->qlam, (void**)&k->qsense, (void**)&k->xlo, (void**)&k->xhi,
                   (void**)&k->Lh, (void**)&k->Ldi, (void**)&k->xu, (void**)&k->au, (void**)&k->w3_hi, (void**)&k->a_hi};
  size_t i;
  if (!k) return;
  flatmpc_softqp_free(&k->qp);
  for (i = 0; i < sizeof(ptrs) / sizeof(ptrs[0]); i++) free(*ptrs[i]);
  free(k);
}

/* The end of the nonzero columns of four rows j.. (hi: each row's, NULL: all cols) */
static int fqp_block_end(const int* hi, int j, int rows, int cols) {
  int e = 0, i;
  if (!hi) return cols;
  for (i = j; i < j + 4 && i < rows; i++)
    if (hi[i] > e) e = hi[i];
  return e < cols ? e : cols;
}

/* y_j = c_j + sum_n W_jn v_n for j < rows (W row-major, cols wide; c NULL: 0), each sum from 0 in the
 * order n = 0, 1, ..: four rows at a time, so that four independent sums share the loop (the same result
 * as one row after the other, without waiting on one addition chain). hi (NULL: none): row j's entries from
 * hi[j] on are zeros, left out of its sum (the same sum: the terms are exact zeros). */
static void fqp_matvec(const double* W, int rows, int cols, const int* hi, const double* v, const double* c,
                       double* y) {
  int j = 0, n;
  for (; j + 4 <= rows; j += 4) {
    const double *w0 = W + (long)j * cols, *w1 = w0 + cols, *w2 = w1 + cols, *w3 = w2 + cols;
    const int e = fqp_block_end(hi, j, rows, cols);
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    for (n = 0; n < e; n++) {
      s0 += w0[n] * v[n];
      s1 += w1[n] * v[n];
      s2 += w2[n] * v[n];
      s3 += w3[n] * v[n];
    }
    y[j] = c ? c[j] + s0 : s0;
    y[j + 1] = c ? c[j + 1] + s1 : s1;
    y[j + 2] = c ? c[j + 2] + s2 : s2;
    y[j + 3] = c ? c[j + 3] + s3 : s3;
  }
  for (; j < rows; j++) {
    const double* w = W + (long)j * cols;
    const int e = fqp_block_end(hi, j, j + 1, cols);
    double s = 0.0;
    for (n = 0; n < e; n++) s += w[n] * v[n];
    y[j] = c ? c[j] + s : s;
  }
}

/* y_j = c_j - W_j0 v_0 - W_j1 v_1 - ... (in this order) for j < rows, four rows at a time (as fqp_matvec). */
static void fqp_base(const double* W, int rows, int cols, const int* hi, const double* v, const double* c,
                     double* y) {
  int j = 0, n;
  for (; j + 4 <= rows; j += 4) {
    const double *w0 = W + (long)j * cols, *w1 = w0 + cols, *w2 = w1 + cols, *w3 = w2 + cols;
    const int e = fqp_block_end(hi, j, rows, cols);
    double s0 = c[j], s1 = c[j + 1], s2 = c[j + 2], s3 = c[j + 3];
    for (n = 0; n < e; n++) {
      s0 -= w0[n] * v[n];
      s1 -= w1[n] * v[n];
      s2 -= w2[n] * v[n];
      s3 -= w3[n] * v[n];
    }
    y[j] = s0;
    y[j + 1] = s1;
    y[j + 2] = s2;
    y[j + 3] = s3;
  }
  for (; j < rows; j++) {
    const double* w = W + (long)j * cols;
    const int e = fqp_block_end(hi, j, j + 1, cols);
    double s = c[j];
    for (n = 0; n < e; n++) s -= w[n] * v[n];
    y[j] = s;
  }
}

/* hi[j] = 1 + the last nonzero column of row j of W (rows x cols, row-major; 0: a zero row) */
static void fqp_row_ends(const double* W, int rows, int cols, int* hi) {
  int j, n;
  for (j = 0; j < rows; j++) {
    for (n = cols; n > 0 && W[(long)j * cols + n - 1] == 0.0; n--) {
    }
    hi[j] = n;
  }
}

/* 1 when the input map and its Jacobians are finite on stage i (rows._stages_not_finite; the stages are
 * columns of U (nu, Np), Jx (nu, nx Np) and Jv (nu, nu Np), column-major). */
static int fqp_stage_finite(const flatmpc_force_qp_t* k, int i) {
  long j, nu = k->nu, nx = k->nx;
  double s = 0.0;
  for (j = 0; j < nu; j++) s += k->U[(long)i * nu + j] - k->U[(long)i * nu + j];
  for (j = 0; j < nu * nx; j++) s += k->Jx[(long)i * nu * nx + j] - k->Jx[(long)i * nu * nx + j];
  for (j = 0; j < nu * nu; j++) s += k->Jv[(long)i * nu * nu + j] - k->Jv[(long)i * nu * nu + j];
  return s == 0.0;
}

/* The input map and its Jacobians along k->Vlin (rows._input_linearization): k->U, k->Jx, k->Jv. */
static void fqp_alpha(flatmpc_force_qp_t* k, const double* x) {
  int nx = k->nx, NU = k->NU, Np = k->Np;
  /* stage starts: x, then x_i = Xfree_i + W3_i Vlin (i = 1..Np-1), W3_i (nx, NU) row-major */
  memcpy(k->X, x, sizeof(double) * nx);
  if (Np > 1) fqp_matvec(k->W3, (Np - 1) * nx, NU, k->w3_hi, k->Vlin, k->Xfree, k->X + nx);
  memcpy(k->V, k->Vlin, sizeof(double) * NU);
  k->arg[0] = k->X;
  k->arg[1] = k->V;
  k->arg[2] = k->D;
  k->arg[3] = k->p;
  k->res[0] = k->U;
  k->res[1] = k->Jx;
  k->res[2] = k->Jv;
  flatmpc_rows_alpha(k->arg, k->res, k->iw, k->w, 0);
  if (k->xlo) { /* a stage with actuator rows not finite: its states clipped to the maps' box, evaluated again */
    int i, a, moved = 0;
    for (i = 0; i < k->nK; i++) {
      if (fqp_stage_finite(k, i)) continue;
      for (a = 0; a < nx; a++) {
        double v = k->X[(long)i * nx + a];
        if (v < k->xlo[a]) v = k->xlo[a];
        if (v > k->xhi[a]) v = k->xhi[a];
        if (v != k->X[(long)i * nx + a]) moved = 1;
        k->X[(long)i * nx + a] = v;
      }
    }
    if (moved) flatmpc_rows_alpha(k->arg, k->res, k->iw, k->w, 0);
  }
}

/* 1 when the inputs k->U of the stages with actuator rows are within their limits (rows._inputs_within_limits). */
static int fqp_inputs_within_limits(const flatmpc_force_qp_t* k) {
  int i;
  for (i = 0; i < k->nK * k->nu; i++)
    if (!(k->U[i] >= k->umin[i % k->nu] && k->U[i] <= k->umax[i % k->nu])) return 0;
  return 1;
}

/* Actuator rows from the linearization along k->Vlin (rows._force_rows_from): into k->A, k->l, k->u from
 * row nr on. */
static void fqp_build(flatmpc_force_qp_t* k) {
  int i, a, b, n, j, nx = k->nx, nu = k->nu, NU = k->NU, nK = k->nK;
  const double* W3 = k->W3;
  for (i = 0; i < nK; i++)
    for (a = 0; a < nu; a++) {
      double* r = k->rows + ((long)i * nu + a) * NU;
      if (i == 0) {
        memset(r, 0, sizeof(double) * NU);
      } else { /* du_i/dx_i dx_i/dV, x_i = W3[i-1] V + ...: each entry summed over x in order (x outermost) */
        const double* w = W3 + (long)(i - 1) * nx * NU;
        for (n = 0; n < NU; n++) r[n] = 0.0;
        for (j = 0; j < nx; j++) {
          const double c = k->Jx[((long)i * nx + j) * nu + a], *wj = w + (long)j * NU;
          const int e = k->w3_hi[(long)(i - 1) * nx + j];
          for (n = 0; n < e; n++) r[n] += c * wj[n];
        }
      }
      for (b = 0; b < nu; b++) r[i * nu + b] += k->Jv[((long)i * nu + b) * nu + a]; /* du_i/dv_i */
    }
  fqp_base(k->rows, nK * nu, NU, k->a_hi + k->nr, k->Vlin, k->U, k->base); /* base = U - rows Vlin */
  for (i = 0; i < nK * nu; i++) {
    double* r = k->rows + (long)i * NU;
    double base = k->base[i], scale = 0.0;
    double* Ar = k->A + (long)(k->nr + i) * NU;
    const int e = k->a_hi[k->nr + i]; /* the row's zeros from e on (a_hi) */
    for (n = 0; n < e; n++) {
      Ar[n] = r[n] * k->Dv[n];
      if (fabs(Ar[n]) > scale) scale = fabs(Ar[n]);
    }
    for (; n < NU; n++) Ar[n] = 0.0;
    if (k->fscale) scale = k->fscale[i];
    else if (scale <= 0.0) scale = 1.0;
    k->rscale[i] = scale;
    for (n = 0; n < e; n++) Ar[n] /= scale;
    k->l[k->nr + i] = (k->umin[i % nu] - base) / scale;
    k->u[k->nr + i] = (k->umax[i % nu] - base) / scale;
  }
}

static void fqp_bounds(flatmpc_force_qp_t* k) {
  int i, n = k->NU;
  for (i = 0; i < k->m; i++) {
    double lo = k->l[i], hi = k->u[i];
    k->qbl[n + i] = lo < -1e30 ? -1e30 : (lo > 1e30 ? 1e30 : lo);
    k->qbu[n + i] = hi > 1e30 ? 1e30 : (hi < -1e30 ? -1e30 : hi);
  }
}

/* x = qH^-1 b through the factor (L y = b, L' x = y; x may be b) */
static void fqp_chol_solve(const flatmpc_force_qp_t* k, const double* b, double* x) {
  int i, c, n = k->NU;
  const double* L = k->Lh;
  for (i = 0; i < n; i++) {
    double s = b[i];
    for (c = 0; c < i; c++) s -= L[(long)i * n + c] * x[c];
    x[i] = s * k->Ldi[i];
  }
  for (i = n - 1; i >= 0; i--) {
    double s = x[i];
    for (c = i + 1; c < n; c++) s -= L[(long)c * n + i] * x[c];
    x[i] = s * k->Ldi[i];
  }
}

/* Lh Lh' = qH. lh_ok = 0 (the solves then all go to DAQP) when qH is not positive definite to working precision or
 * is ill-conditioned: the squared ratio of the factor's largest to smallest pivot, or the estimate of cond(qH) by
 * UNC_ITER power iterations on qH and on its inverse (through the factor, from a fixed start), above UNC_COND,
 * where the unconstrained minimizer is not determined to the accuracy its bound test needs (a plant beside a
 * singular point of its input map: cond 1e10-1e18, measured). */
#define UNC_COND 1e8
#define UNC_ITER 8
static void fqp_factor(flatmpc_force_qp_t* k) {
  int i, j, c, n = k->NU;
  double* L = k->Lh;
  double dmin = HUGE_VAL, dmax = 0.0;
  k->lh_ok = 0;
  for (j = 0; j < n; j++) {
    double d = k->qH[(long)j * n + j];
    for (c = 0; c < j; c++) d -= L[(long)j * n + c] * L[(long)j * n + c];
    if (!(d > 1e-14 * fabs(k->qH[(long)j * n + j]) && d > 0.0)) return;
    d = sqrt(d);
    if (d < dmin) dmin = d;
    if (d > dmax) dmax = d;
    L[(long)j * n + j] = d;
    k->Ldi[j] = 1.0 / d;
    for (i = j + 1; i < n; i++) {
      double s = k->qH[(long)i * n + j];
      for (c = 0; c < j; c++) s -= L[(long)i * n + c] * L[(long)j * n + c];
      L[(long)i * n + j] = s / d;
    }
  }
  if (!((dmax / dmin) * (dmax / dmin) <= UNC_COND)) return;
  {
    double big = 0.0, small = 0.0, *v = k->xu, *y = k->au; /* (scratch: the solves overwrite both) */
    int it;
    for (i = 0; i < n; i++) v[i] = 1.0 + 0.618 * (double)((i * 7) % 11);
    for (it = 0; it < UNC_ITER; it++) { /* |qH v| / |v|: to the largest eigenvalue */
      double nv = 0.0, ny = 0.0;
      for (i = 0; i < n; i++) {
        double t = 0.0;
        for (c = 0; c < n; c++) t += k->qH[(long)i * n + c] * v[c];
        y[i] = t;
        ny += t * t;
        nv += v[i] * v[i];
      }
      big = sqrt(ny / nv);
      for (i = 0; i < n; i++) v[i] = y[i] / sqrt(ny);
    }
    for (i = 0; i < n; i++) v[i] = 1.0 + 0.618 * (double)((i * 7) % 11);
    for (it = 0; it < UNC_ITER; it++) { /* |qH^-1 v| / |v|: to the inverse of the smallest */
      double nv = 0.0, ny = 0.0;
      for (i = 0; i < n; i++) nv += v[i] * v[i];
      fqp_chol_solve(k, v, y);
      for (i = 0; i < n; i++) ny += y[i] * y[i];
      small = sqrt(ny / nv);
      for (i = 0; i < n; i++) v[i] = y[i] / sqrt(ny);
    }
    k->lh_ok = big * small <= UNC_COND && big * small == big * small;
  }
}

/* 1 when the unconstrained minimizer xu = -qH^-1 qf lies inside every bound (the simple bounds and all rows, soft
 * ones too) by more than the primal tolerance: no constraint can be active at the QP's solution, which is xu with
 * every multiplier zero (a soft row inside its bounds needs no slack). */
static int fqp_unc(flatmpc_force_qp_t* k) {
  int i, n = k->NU;
  const double tol = k->primal_tol;
  double* x = k->xu;
  for (i = 0; i < n; i++) x[i] = -k->qf[i];
  fqp_chol_solve(k, x, x);
  for (i = 0; i < n; i++)
    if (!(x[i] > k->qbl[i] + tol && x[i] < k->qbu[i] - tol)) return 0; /* (also NaN) */
  fqp_matvec(k->A, k->m, n, k->a_hi, x, NULL, k->au);
  for (i = 0; i < k->m; i++)
    if (!(k->au[i] > k->qbl[n + i] + tol && k->au[i] < k->qbu[n + i] - tol)) return 0;
  return 1;
}

/* A solve after new actuator rows (rows nr..) and the data in mask; row0 the first row of A that changed
 * (nr: the actuator rows only; 0: the state rows too). A solve that fqp_unc decides leaves DAQP alone: what
 * changed for it (mask, row0) waits for its next call. */
static int fqp_solve(flatmpc_force_qp_t* k, int mask, int row0, double* x_qp) {
  int iter, flag, i, finite = 1;
  fqp_bounds(k);
  if (k->unc_first && k->lh_ok && fqp_unc(k)) {
    memcpy(x_qp, k->xu, sizeof(double) * k->NU);
    memset(k->qlam, 0, sizeof(double) * (k->NU + k->m));
    k->pend_mask |= mask;
    if (row0 < k->pend_row0) k->pend_row0 = row0;
    k->n_unc++;
    return 1; /* DAQP's exit flag of an optimal solution */
  }
  mask |= k->pend_mask;
  if (k->pend_row0 < row0) row0 = k->pend_row0;
  k->pend_mask = 0;
  k->pend_row0 = k->m;
  flag = flatmpc_softqp_solve_rows(&k->qp, mask, row0, k->xq, &iter);
  for (i = 0; i < k->NU; i++) finite &= (k->xq[i] - k->xq[i] == 0.0);
  memcpy(x_qp, k->xq, sizeof(double) * k->NU);
  return finite ? flag : -200;
}

/* 1 when no actuator row is active at x_qp (rows._rows_inactive): each one's multiplier zero and the row
 * inside its bounds by more than the primal tolerance, so none is in DAQP's working set. */
static int fqp_rows_inactive(flatmpc_force_qp_t* k, const double* x_qp) {
  int i, r, n = k->nK * k->nu;
  double tol = k->primal_tol;
  for (i = 0; i < n; i++)
    if (k->qlam[k->NU + k->nr + i] != 0.0) return 0;
  fqp_matvec(k->A + (long)k->nr * k->NU, n, k->NU, k->a_hi + k->nr, x_qp, NULL, k->ax); /* the rows at x_qp */
  for (i = 0; i < n; i++) {
    r = k->nr + i;
    if (!(k->ax[i] > k->l[r] + tol && k->ax[i] < k->u[r] - tol)) return 0;
  }
  return 1;
}

flatmpc_force_qp_t* flatmpc_force_qp_new(int nx, int nu, int nb, int n_p, int Np, int nK, int nr, int ns,
                                         const int* soft, const double* q, const double* h, const double* H,
                                         const double* g, const double* lb, const double* ub, const double* A,
                                         const double* l, const double* u, const double* umin,
                                         const double* umax, const double* Dv, const double* fscale,
                                         const double* p, double relin_tol, double primal_tol, int iter_limit) {
  int ok = 1, sz_arg, sz_res, sz_iw, sz_w, NU = Np * nu, m = nr + nK * nu, nt = NU + m, i;
  flatmpc_force_qp_t* k = calloc(1, sizeof(flatmpc_force_qp_t));
  if (!k) return NULL;
  k->nx = nx; k->nu = nu; k->nb = nb; k->Np = Np; k->NU = NU; k->nK = nK; k->nr = nr; k->m = m;
  k->relin_tol = relin_tol;
  k->primal_tol = primal_tol;
  k->exact_skip = 1;
  k->unc_first = 0; /* the linear-map step turns it on (flatmpc_rows_step_new) */
  k->pend_mask = 0;
  k->pend_row0 = m;
  flatmpc_rows_alpha_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  k->umin = fqp_alloc(nu, sizeof(double), &ok);
  k->umax = fqp_alloc(nu, sizeof(double), &ok);
  k->Dv = fqp_alloc(NU, sizeof(double), &ok);
  k->fscale = fscale ? fqp_alloc(nK * nu, sizeof(double), &ok) : NULL;
  k->p = fqp_alloc(n_p, sizeof(double), &ok);
  k->X = fqp_alloc(Np * nx, sizeof(double), &ok);
  k->V = fqp_alloc(NU, sizeof(double), &ok);
  k->D = fqp_alloc(Np * nb, sizeof(double), &ok);
  k->U = fqp_alloc(NU, sizeof(double), &ok);
  k->Jx = fqp_alloc(Np * nu * nx, sizeof(double), &ok);
  k->Jv = fqp_alloc(Np * nu * nu, sizeof(double), &ok);
  k->arg = fqp_alloc(sz_arg > 4 ? sz_arg : 4, sizeof(double*), &ok);
  k->res = fqp_alloc(sz_res > 3 ? sz_res : 3, sizeof(double*), &ok);
  k->iw = fqp_alloc(sz_iw, sizeof(int), &ok);
  k->w = fqp_alloc(sz_w, sizeof(double), &ok);
  k->Xfree = fqp_alloc(Np * nx, sizeof(double), &ok);
  k->Vlin = fqp_alloc(NU, sizeof(double), &ok);
  k->rows = fqp_alloc((long)nK * nu * NU, sizeof(double), &ok);
  k->base = fqp_alloc(nK * nu, sizeof(double), &ok);
  k->ax = fqp_alloc(nK * nu, sizeof(double), &ok);
  k->A = fqp_alloc((long)m * NU, sizeof(double), &ok);
  k->l = fqp_alloc(m, sizeof(double), &ok);
  k->u = fqp_alloc(m, sizeof(double), &ok);
  k->x0 = fqp_alloc(nx, sizeof(double), &ok);
  k->rscale = fqp_alloc(nK * nu, sizeof(double), &ok);
  k->sq = fqp_alloc(ns, sizeof(double), &ok);
  k->sh = fqp_alloc(ns, sizeof(double), &ok);
  k->xq = fqp_alloc(NU, sizeof(double), &ok);
  k->soft = fqp_alloc(ns, sizeof(int), &ok);
  k->qH = fqp_alloc((long)NU * NU, sizeof(double), &ok);
  k->qf = fqp_alloc(NU, sizeof(double), &ok);
  k->qbu = fqp_alloc(nt, sizeof(double), &ok);
  k->qbl = fqp_alloc(nt, sizeof(double), &ok);
  k->qw = fqp_alloc(nt, sizeof(double), &ok);
  k->qrho = fqp_alloc(nt, sizeof(double), &ok);
  k->qlam = fqp_alloc(nt, sizeof(double), &ok);
  k->qsense = fqp_alloc(nt, sizeof(int), &ok);
  k->Lh = fqp_alloc((long)NU * NU, sizeof(double), &ok);
  k->Ldi = fqp_alloc(NU, sizeof(double), &ok);
  k->xu = fqp_alloc(NU, sizeof(double), &ok);
  k->au = fqp_alloc(m > NU ? m : NU, sizeof(double), &ok); /* (also the factor's scratch, NU) */
  k->w3_hi = fqp_alloc((long)Np * nx, sizeof(int), &ok);
  k->a_hi = fqp_alloc(m, sizeof(int), &ok);
  if (!ok) {
    flatmpc_force_qp_free(k);
    return NULL;
  }
  memcpy(k->umin, umin, sizeof(double) * nu);
  memcpy(k->umax, umax, sizeof(double) * nu);
  memcpy(k->Dv, Dv, sizeof(double) * NU);
  if (fscale) memcpy(k->fscale, fscale, sizeof(double) * nK * nu);
  if (n_p) memcpy(k->p, p, sizeof(double) * n_p);
  memcpy(k->soft, soft, sizeof(int) * ns);
  memcpy(k->sq, q, sizeof(double) * ns);
  memcpy(k->sh, h, sizeof(double) * ns);
  memcpy(k->qH, H, sizeof(double) * NU * NU);
  fqp_factor(k);
  memcpy(k->qf, g, sizeof(double) * NU);
  memcpy(k->A, A, sizeof(double) * m * NU);
  for (i = 0; i < Np * nx; i++) k->w3_hi[i] = (i / nx + 1) * nu;
  fqp_row_ends(k->A, nr, NU, k->a_hi);
  for (i = 0; i < nK * nu; i++) k->a_hi[nr + i] = (i / nu + 1) * nu;
  memcpy(k->l, l, sizeof(double) * m);
  memcpy(k->u, u, sizeof(double) * m);
  for (i = 0; i < NU; i++) {
    k->qbl[i] = lb[i] < -1e30 ? -1e30 : lb[i];
    k->qbu[i] = ub[i] > 1e30 ? 1e30 : ub[i];
  }
  fqp_bounds(k);
  flatmpc_softqp_bind(&k->qp, NU, m, ns, k->soft, k->qH, k->qf, k->A, k->qbu, k->qbl, k->qsense, k->qw,
                      k->qrho, k->qlam, primal_tol, iter_limit);
  if (flatmpc_softqp_setup(&k->qp, q, h) < 0) {
    flatmpc_force_qp_free(k);
    return NULL;
  }
  return k;
}

int flatmpc_force_qp_first(flatmpc_force_qp_t* k, const double* x, const double* Xfree, const double* W3,
                           const double* D, const double* Vlin, const double* gs, const double* H,
                           const double* Astate, const double* lstate, const double* ustate, double* x_qp) {
  int mask = 0, NU = k->NU, row0 = k->nr;
  memcpy(k->Xfree, Xfree, sizeof(double) * k->Np * k->nx);
  k->W3 = W3;
  if (k->nb) memcpy(k->D, D, sizeof(double) * k->Np * k->nb);
  memcpy(k->Vlin, Vlin, sizeof(double) * NU);
  memcpy(k->qf, gs, sizeof(double) * NU);
  memcpy(k->x0, x, sizeof(double) * k->nx); /* the stage start of the re-linearizations */
  if (H) {
    memcpy(k->qH, H, sizeof(double) * NU * NU);
    fqp_factor(k);
    mask |= DAQP_UPDATE_Rinv;
  }
  if (k->nr) {
    if (Astate && memcmp(k->A, Astate, sizeof(double) * k->nr * NU)) { /* new state rows: DAQP's M of all rows */
      memcpy(k->A, Astate, sizeof(double) * k->nr * NU);
      fqp_row_ends(k->A, k->nr, NU, k->a_hi);
      row0 = 0;
    }
    memcpy(k->l, lstate, sizeof(double) * k->nr);
    memcpy(k->u, ustate, sizeof(double) * k->nr);
  }
  fqp_alpha(k, x);
  fqp_build(k);
  return fqp_solve(k, mask, row0, x_qp);
}

int flatmpc_force_qp_relinearize(flatmpc_force_qp_t* k, int flag, int n_more, double* x_qp, int* solves) {
  int it, n, NU = k->NU, inactive;
  *solves = 0;
  for (it = 0; it < n_more; it++) {
    double ref = 0.0, move = 0.0;
    if (flag != 1 && flag != 2) break;
    for (n = 0; n < NU; n++) {
      double v = k->Dv[n] * x_qp[n];
      if (fabs(v) > ref) ref = fabs(v);
    }
    ref += 1e-12;
    for (n = 0; n < NU; n++) {
      double d = fabs(k->Dv[n] * x_qp[n] - k->Vlin[n]);
      if (d > move) move = d;
    }
    if (move <= k->relin_tol * ref) break;
    inactive = k->exact_skip && fqp_rows_inactive(k, x_qp);
    for (n = 0; n < NU; n++) k->Vlin[n] = k->Dv[n] * x_qp[n];
    fqp_alpha(k, k->x0);
    if (inactive && fqp_inputs_within_limits(k)) break; /* the re-solve would return x_qp (header) */
    fqp_build(k);
    flag = fqp_solve(k, 0, k->nr, x_qp);
    (*solves)++;
  }
  return flag;
}

void flatmpc_force_qp_rows(const flatmpc_force_qp_t* k, double* A, double* l, double* u, double* scale) {
  memcpy(A, k->A, sizeof(double) * k->m * k->NU);
  memcpy(l, k->l, sizeof(double) * k->m);
  memcpy(u, k->u, sizeof(double) * k->m);
  if (scale) memcpy(scale, k->rscale, sizeof(double) * k->nK * k->nu);
}

void flatmpc_force_qp_multipliers(const flatmpc_force_qp_t* k, double* y, double* scale) {
  memcpy(y, k->qlam + k->NU, sizeof(double) * k->m);
  if (scale) memcpy(scale, k->rscale, sizeof(double) * k->nK * k->nu);
}

void flatmpc_force_qp_penalty(flatmpc_force_qp_t* k, const double* q, const double* h) {
  memcpy(k->sq, q, sizeof(double) * k->qp.ns);
  memcpy(k->sh, h, sizeof(double) * k->qp.ns);
  flatmpc_softqp_penalty(&k->qp, q, h);
}

void flatmpc_force_qp_cold(flatmpc_force_qp_t* k) {
  flatmpc_softqp_setup(&k->qp, k->sq, k->sh); /* (forms all of DAQP's data: nothing left pending) */
  k->pend_mask = 0;
  k->pend_row0 = k->m;
}

void flatmpc_force_qp_exact_skip(flatmpc_force_qp_t* k, int on) { k->exact_skip = on != 0; }

void flatmpc_force_qp_unconstrained_first(flatmpc_force_qp_t* k, int on) { k->unc_first = on != 0; }

long flatmpc_force_qp_unconstrained_solves(const flatmpc_force_qp_t* k) { return k->n_unc; }

int flatmpc_force_qp_box(flatmpc_force_qp_t* k, const double* lo, const double* hi) {
  int ok = 1, a;
  free(k->xlo);
  free(k->xhi);
  k->xlo = fqp_alloc(k->nx, sizeof(double), &ok);
  k->xhi = fqp_alloc(k->nx, sizeof(double), &ok);
  if (!ok) {
    free(k->xlo);
    free(k->xhi);
    k->xlo = k->xhi = NULL;
    return 0;
  }
  for (a = 0; a < k->nx; a++) {
    k->xlo[a] = lo[a];
    k->xhi[a] = hi[a];
  }
  return 1;
}

void flatmpc_force_qp_keep_rows(flatmpc_force_qp_t* k, int on) { k->qp.keep_rows = on != 0; }

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif
