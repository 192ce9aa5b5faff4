/* flatmpc_softqp: see flatmpc_softqp.h. The calls a user of the Python wheel makes for soft rows:
 * setup with the soft senses, soft_weights, then update + solve per step; and the solve after a change of
 * the last rows only (flatmpc_softqp_solve_rows), which forms DAQP's M for those rows alone. */
#include <math.h>
#include <string.h>

#include "flatmpc_softqp.h"

/* GCC: this file at -O2 with its loops vectorized, whatever the flags of the library it is part of (a large one
 * is built at -O1 for its generated functions); the rest of the translation unit keeps its flags */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("O2", "tree-loop-vectorize")
#endif

void flatmpc_softqp_bind(flatmpc_softqp_t* s, int n, int m, int ns, const int* soft, double* H, double* f,
                         double* A, double* bupper, double* blower, int* sense, double* w, double* rho,
                         double* lam, double primal_tol, int iter_limit) {
  s->n = n;
  s->m = m;
  s->ns = ns;
  s->soft = soft;
  s->H = H;
  s->f = f;
  s->A = A;
  s->bupper = bupper;
  s->blower = blower;
  s->sense = sense;
  s->w = w;
  s->rho = rho;
  s->lam = lam;
  s->primal_tol = primal_tol;
  s->iter_limit = iter_limit;
  s->rows_kept = 0;
  s->keep_rows = 1;
}

int flatmpc_softqp_penalty(flatmpc_softqp_t* s, const double* q, const double* h) {
  int k;
  for (k = 0; k < s->ns; k++) {
    s->w[s->n + s->soft[k]] = q[k];
    s->rho[s->n + s->soft[k]] = 1.0 / h[k];
  }
  return daqp_set_soft_weights(&s->daqp.work, s->rho, s->rho, s->w, s->w);
}

int flatmpc_softqp_setup(flatmpc_softqp_t* s, const double* q, const double* h) {
  int k, flag, nt = s->n + s->m;
  memset(s->sense, 0, sizeof(int) * nt);
  memset(s->w, 0, sizeof(double) * nt);
  memset(s->rho, 0, sizeof(double) * nt);
  for (k = 0; k < s->ns; k++) s->sense[s->n + s->soft[k]] = DAQP_SOFT;
  s->rows_kept = 0; /* the setup forms M before it normalizes the factor of H */
  flag = flatmpc_daqp_setup(&s->daqp, s->n, nt, s->n, s->H, s->f, s->A, s->bupper, s->blower, s->sense,
                            s->primal_tol, s->iter_limit);
  if (flag < 0) return flag;
  return flatmpc_softqp_penalty(s, q, h) ? flag : FLATMPC_SOFTQP_NO_WEIGHTS;
}

int flatmpc_softqp_solve(flatmpc_softqp_t* s, int mask, double* x, int* iter) {
  double fval;
  return flatmpc_daqp_solve(&s->daqp, mask, x, s->lam, &fval, iter);
}

/* M's rows m_r = a_r Rinv (a_r with its first ns entries divided by DAQP's scaling of the simple bounds, as
 * daqp_update_M does with a normalized Rinv), four rows a[0..3] at a time and two columns (i0, i0 + 1) per
 * sweep: DAQP's daqp_rinv_product_block (utils.c) with its sums, in its order, started at the last column top
 * where one of the four rows is nonzero (the terms above it are exact zeros: the same sums). */
static void sqp_rinv_rows(const double* Rinv, const double** a, double** m, int n, int top) {
  int i0, j;
  const double *a0 = a[0], *a1 = a[1], *a2 = a[2], *a3 = a[3], *r;
  for (i0 = n - 2; i0 >= 0; i0 -= 2) {
    double s00 = 0, s10 = 0, s20 = 0, s30 = 0, s01, s11, s21, s31;
    r = Rinv + DAQP_R_OFFSET((i0 + 1), n) + i0;
    s01 = a0[i0 + 1] * r[1];
    s11 = a1[i0 + 1] * r[1];
    s21 = a2[i0 + 1] * r[1];
    s31 = a3[i0 + 1] * r[1];
    for (j = i0 < top ? i0 : top; j >= 0; j--) {
      const double x0 = a0[j], x1 = a1[j], x2 = a2[j], x3 = a3[j];
      double r0, r1;
      r = Rinv + DAQP_R_OFFSET(j, n) + i0;
      r0 = r[0];
      r1 = r[1];
      s00 += x0 * r0; s01 += x0 * r1;
      s10 += x1 * r0; s11 += x1 * r1;
      s20 += x2 * r0; s21 += x2 * r1;
      s30 += x3 * r0; s31 += x3 * r1;
    }
    m[0][i0] = s00; m[0][i0 + 1] = s01;
    m[1][i0] = s10; m[1][i0 + 1] = s11;
    m[2][i0] = s20; m[2][i0 + 1] = s21;
    m[3][i0] = s30; m[3][i0 + 1] = s31;
  }
  if (n % 2) { /* (all four read before any is written: a padded row is its block mate's memory) */
    const double s0 = a0[0] * Rinv[0], s1 = a1[0] * Rinv[0], s2 = a2[0] * Rinv[0], s3 = a3[0] * Rinv[0];
    m[0][0] = s0; m[1][0] = s1; m[2][0] = s2; m[3][0] = s3;
  }
}

/* DAQP's M (and the rows' normalization) for the general rows row0.. only, as daqp_update_M and
 * daqp_normalize_M form them, then the working set reset (its factors are formed again); 0 when the
 * workspace is not one this covers (nothing changed), -1 at a zero row (rows changed that DAQP's update of
 * all of M forms again): a pending or reduced LDP, a Cholesky factor not inverted, a regularized or diagonal
 * Hessian, an AVI, a hierarchy, branch and bound, or a zero row. */
static int sqp_update_rows(flatmpc_softqp_t* s, int row0) {
  DAQPWorkspace* w = &s->daqp.work;
  const int n = w->n, mA = w->m - w->ms;
  const int ns = (w->state & DAQP_STATE_RINV_NORMALIZED) ? w->ms : 0;
  const double* A = s->daqp.qp.A;
  int i, j, k;
  if (row0 < 0 || row0 >= mA || !A || !w->Rinv || !w->M || !w->scaling) return 0;
  if ((w->state & (DAQP_STATE_PENDING | DAQP_STATE_CHOLESKY_PENDING)) || w->n_prox || w->avi || w->bnb ||
      w->hierarchy || w->eq)
    return 0;
  for (i = w->ms; i < w->m; i++)
    if (w->sense[i] & DAQP_ZERO_ROW) return 0;
  for (k = row0; k < mA; k += 4) {
    const double* a[4];
    double* m[4];
    int top = 0;
    for (i = 0; i < 4; i++) { /* the last row fills an incomplete block (written twice, the same values) */
      const int row = k + i < mA ? k + i : mA - 1;
      const double* ar = A + (long)row * n;
      m[i] = w->M + (long)row * n;
      if (ns > 0) { /* the scaling undone in place in M, as daqp_update_M */
        for (j = 0; j < ns; j++) m[i][j] = ar[j] / w->scaling[j];
        for (; j < n; j++) m[i][j] = ar[j];
        a[i] = m[i];
      } else {
        a[i] = ar;
      }
      for (j = n - 1; j > top; j--)
        if (a[i][j] != 0.0) break;
      if (j > top) top = j;
    }
    sqp_rinv_rows(w->Rinv, a, m, n, top);
  }
  for (i = w->ms + row0; i < w->m; i++) { /* daqp_normalize_M's normalization of these rows */
    double* mi = w->M + (long)(i - w->ms) * n;
    double sc = 0;
    for (j = 0; j < n; j++) sc += mi[j] * mi[j];
    if (sc < w->settings->zero_tol) return -1;
    sc = 1 / sqrt(sc);
    w->scaling[i] = sc;
    for (j = 0; j < n; j++) mi[j] *= sc;
  }
  reset_daqp_workspace(w); /* the working set's factors are formed again (daqp_update_M) */
  return 1;
}

int flatmpc_softqp_solve_rows(flatmpc_softqp_t* s, int mask, int row0, double* x, int* iter) {
  const DAQPWorkspace* w = &s->daqp.work;
  int kept;
  if (s->keep_rows && s->daqp.ready && !(mask & (DAQP_UPDATE_Rinv | DAQP_UPDATE_M | DAQP_UPDATE_sense))) {
    /* the new rows only when the rest of M is kept, else all of it: M formed here, then d, v by DAQP */
    kept = (w->state & DAQP_STATE_RINV_NORMALIZED) != 0;
    if (sqp_update_rows(s, s->rows_kept ? row0 : 0) > 0) {
      const int flag = flatmpc_softqp_solve(s, mask | DAQP_UPDATE_d | DAQP_UPDATE_v, x, iter);
      s->rows_kept = kept && !(w->state & DAQP_STATE_PENDING);
      return flag;
    }
  }
  /* DAQP's M formed with the normalized factor: the factor normalized now and kept by this update */
  kept = s->daqp.ready && !(mask & DAQP_UPDATE_Rinv) && (w->state & DAQP_STATE_RINV_NORMALIZED) &&
         !(w->state & (DAQP_STATE_PENDING | DAQP_STATE_CHOLESKY_PENDING));
  s->rows_kept = 0;
  {
    const int flag = flatmpc_softqp_solve(s, mask | DAQP_UPDATE_M | DAQP_UPDATE_d | DAQP_UPDATE_v, x, iter);
    s->rows_kept = kept && !(w->state & DAQP_STATE_PENDING);
    return flag;
  }
}

void flatmpc_softqp_free(flatmpc_softqp_t* s) { flatmpc_daqp_free(&s->daqp); }

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif
