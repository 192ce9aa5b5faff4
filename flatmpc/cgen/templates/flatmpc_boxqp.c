/* flatmpc_boxqp: see flatmpc_boxqp.h. */
#include "flatmpc_boxqp.h"

/* LDL' of the free block H_FF into w->L (nf x nf, column-major; unit lower part below the
 * diagonal, the reciprocal of D on the diagonal); 0 on success, 1 when H_FF is not positive
 * definite. No square roots. */
static int boxqp_factor(int n, int nf, const flatmpc_real* H, const flatmpc_boxqp_work* w) {
  int i, j, k;
  flatmpc_real* L = w->L;
  flatmpc_real* t = w->step; /* scratch: t_k = L_jk d_k */
  for (j = 0; j < nf; ++j) {
    int cj = w->free_idx[j];
    flatmpc_real d = H[cj + cj * n];
    for (k = 0; k < j; ++k) {
      t[k] = L[j + k * nf] / L[k + k * nf];
      d -= t[k] * L[j + k * nf];
    }
    if (!(d > 0)) return 1;
    L[j + j * nf] = 1 / d;
    for (i = j + 1; i < nf; ++i) {
      flatmpc_real s = H[w->free_idx[i] + cj * n];
      for (k = 0; k < j; ++k) s -= L[i + k * nf] * t[k];
      L[i + j * nf] = s * L[j + j * nf];
    }
  }
  return 0;
}

int flatmpc_boxqp_solve(int n, const flatmpc_real* H, const flatmpc_real* g, const flatmpc_real* lb,
                        const flatmpc_real* ub, flatmpc_real* x, int max_iter, flatmpc_real tol,
                        const flatmpc_boxqp_work* w, int* iterations) {
  int i, j, k, it = 0, nf, at_min = 0;
  flatmpc_real* grad = w->grad;
  flatmpc_real* p = w->step;
  flatmpc_real* L = w->L;
  for (i = 0; i < n; ++i) {
    if (g[i] - g[i] != 0) { *iterations = 0; return FLATMPC_BOXQP_NONFINITE; }
    if (!(x[i] - x[i] == 0)) x[i] = 0;
    w->fixed[i] = 0;
    if (x[i] <= lb[i]) { x[i] = lb[i]; w->fixed[i] = -1; }
    else if (x[i] >= ub[i]) { x[i] = ub[i]; w->fixed[i] = 1; }
  }
  for (;;) {
    if (at_min) {
      /* multipliers of the fixed bounds: grad_i at a lower bound, -grad_i at an upper one */
      int worst = -1;
      flatmpc_real lam_min = -tol;
      for (i = 0; i < n; ++i) {
        flatmpc_real s, lam;
        if (w->fixed[i] == 0) continue;
        s = g[i];
        for (j = 0; j < n; ++j) s += H[i + j * n] * x[j];
        lam = w->fixed[i] < 0 ? s : -s;
        if (lam < lam_min) { lam_min = lam; worst = i; }
      }
      if (worst < 0) { *iterations = it; return FLATMPC_BOXQP_SOLVED; }
      w->fixed[worst] = 0;
      at_min = 0;
    }
    if (it >= max_iter) { *iterations = it; return FLATMPC_BOXQP_MAX_ITER; }
    ++it;
    nf = 0;
    for (i = 0; i < n; ++i) if (w->fixed[i] == 0) w->free_idx[nf++] = i;
    if (nf == 0) { at_min = 1; continue; }
    /* gradient on the free coordinates */
    for (k = 0; k < nf; ++k) {
      flatmpc_real s;
      i = w->free_idx[k];
      s = g[i];
      for (j = 0; j < n; ++j) s += H[i + j * n] * x[j];
      grad[k] = s;
    }
    if (boxqp_factor(n, nf, H, w)) { *iterations = it; return FLATMPC_BOXQP_NOT_CONVEX; }
    /* H_FF p = -grad_F with H_FF = L D L': forward, diagonal, backward */
    for (i = 0; i < nf; ++i) {
      flatmpc_real s = -grad[i];
      for (k = 0; k < i; ++k) s -= L[i + k * nf] * p[k];
      p[i] = s;
    }
    for (i = 0; i < nf; ++i) p[i] *= L[i + i * nf];
    for (i = nf - 1; i >= 0; --i) {
      flatmpc_real s = p[i];
      for (k = i + 1; k < nf; ++k) s -= L[k + i * nf] * p[k];
      p[i] = s;
    }
    {
      /* longest step in [0, 1] that stays in the box; the first blocking bound is fixed */
      flatmpc_real alpha = 1;
      int block = -1;
      for (k = 0; k < nf; ++k) {
        i = w->free_idx[k];
        if (p[k] < 0 && lb[i] > -INFINITY) {
          flatmpc_real a = (lb[i] - x[i]) / p[k];
          if (a < alpha) { alpha = a; block = k; }
        } else if (p[k] > 0 && ub[i] < INFINITY) {
          flatmpc_real a = (ub[i] - x[i]) / p[k];
          if (a < alpha) { alpha = a; block = k; }
        }
      }
      if (block < 0) {
        for (k = 0; k < nf; ++k) x[w->free_idx[k]] += p[k];
        at_min = 1;
      } else {
        if (alpha < 0) alpha = 0;
        for (k = 0; k < nf; ++k) x[w->free_idx[k]] += alpha * p[k];
        i = w->free_idx[block];
        if (p[block] < 0) { x[i] = lb[i]; w->fixed[i] = -1; }
        else { x[i] = ub[i]; w->fixed[i] = 1; }
      }
    }
  }
}
