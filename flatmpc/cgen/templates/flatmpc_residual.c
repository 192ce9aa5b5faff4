/* flatmpc_residual: see flatmpc_residual.h. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "flatmpc_residual.h"

/* GCC: this file at -O2 with its loops vectorized, whatever the flags of the library it is part of (a large one
 * is built at -O1 for its generated functions); the rest of the translation unit keeps its flags */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("O2", "tree-loop-vectorize")
#endif

/* FLATMPC_CD_NX, _NU, _NB (defined before this file in the unit, optional): the sizes known when compiling,
 * the small loops unrolled; without them the same code with the sizes at run time */
#ifdef FLATMPC_CD_NX
#define RES_NX(k) FLATMPC_CD_NX
#else
#define RES_NX(k) ((k)->nx)
#endif
#ifdef FLATMPC_CD_NU
#define RES_NU(k) FLATMPC_CD_NU
#else
#define RES_NU(k) ((k)->nu)
#endif
#ifdef FLATMPC_CD_NB
#define RES_NB(k) FLATMPC_CD_NB
#else
#define RES_NB(k) ((k)->nb)
#endif

int flatmpc_res_sample(const double** arg, double** res, int* iw, double* w, int mem);
int flatmpc_res_sample_work(int* sz_arg, int* sz_res, int* sz_iw, int* sz_w);

struct flatmpc_residual {
  int nx, nu, nb, nd, Np, NU, K, n_p;
  double Ts;
  double *M, *N, *z0, *p, *tpow;
  /* the columns where W1 or W2 is nonzero, row i's at wcol[wstart[i] .. wstart[i+1]), their entries w1, w2 */
  int *wcol, *wstart;
  double *w1, *w2;
  double *Xc, *Uc, *D0, *D1, *D2, *Xn, *A1, *A2, *r, *zbar, *zex;
  int *glo, *ghi; /* Gr's rows: their nonzero columns within [glo, ghi) (flatmpc_residual_ranges; all of them) */
  const double** arg;
  double** res;
  int* iw;
  double* w;
};

void flatmpc_residual_free(flatmpc_residual_t* k) {
  if (!k) return;
  free(k->M); free(k->N); free(k->z0); free(k->p); free(k->tpow);
  free(k->wcol); free(k->wstart); free(k->w1); free(k->w2);
  free(k->Xc); free(k->Uc); free(k->D0); free(k->D1); free(k->D2); free(k->Xn); free(k->A1); free(k->A2);
  free(k->r); free(k->zbar); free(k->zex); free(k->glo); free(k->ghi); free(k->arg); free(k->res); free(k->iw); free(k->w);
  free(k);
}

static double* res_copy(const double* src, long n, int* ok) {
  double* d = calloc(n > 0 ? n : 1, sizeof(double));
  if (!d) { *ok = 0; return NULL; }
  if (src && n > 0) memcpy(d, src, sizeof(double) * n);
  return d;
}

flatmpc_residual_t* flatmpc_residual_new(int nx, int nu, int nb, int nd, int n_p, int Np, int hermite_orders,
                                         double Ts, const double* M, const double* N, const double* z0,
                                         const double* W1, const double* W2, const double* p) {
  int ok = 1, sa, sr, si, sw, K = hermite_orders, NU = Np * nu, cols = K ? K * Np : Np;
  flatmpc_residual_t* k = calloc(1, sizeof(flatmpc_residual_t));
  if (!k) return NULL;
  k->nx = nx; k->nu = nu; k->nb = nb; k->nd = nd; k->Np = Np; k->NU = NU; k->K = K; k->n_p = n_p; k->Ts = Ts;
  flatmpc_res_sample_work(&sa, &sr, &si, &sw);
  k->M = res_copy(M, (long)nx * nx, &ok);
  k->N = res_copy(N, (long)nx * nb, &ok);
  k->z0 = res_copy(z0, nx, &ok);
  k->p = res_copy(p, n_p, &ok);
  k->Xc = res_copy(NULL, (long)Np * nx, &ok);
  k->Uc = res_copy(NULL, (long)Np * nu, &ok);
  k->D0 = res_copy(NULL, (long)nd * cols, &ok);
  k->D1 = res_copy(NULL, (long)nd * cols, &ok);
  k->D2 = res_copy(NULL, (long)nd * cols, &ok);
  k->Xn = res_copy(NULL, (long)Np * nx, &ok);
  k->A1 = res_copy(NULL, (long)Np * nb, &ok);
  k->A2 = res_copy(NULL, (long)Np * nb, &ok);
  k->r = res_copy(NULL, (long)Np * nx, &ok);
  k->zbar = res_copy(NULL, nx, &ok);
  k->zex = res_copy(NULL, nx, &ok);
  k->tpow = res_copy(NULL, K > 0 ? K : 1, &ok);
  k->wcol = calloc((size_t)Np * (Np + 1) + 1, sizeof(int));
  k->wstart = calloc((size_t)Np + 1, sizeof(int));
  k->glo = calloc((size_t)NU + 1, sizeof(int));
  k->ghi = calloc((size_t)NU + 1, sizeof(int));
  k->w1 = res_copy(NULL, (long)Np * (Np + 1), &ok);
  k->w2 = res_copy(NULL, (long)Np * (Np + 1), &ok);
  if (ok && k->wcol && k->wstart && k->glo && k->ghi) {
    int i, c, n = 0;
    for (i = 0; i < NU; i++) k->ghi[i] = Np * nx;
    for (i = 0; i < K; i++) k->tpow[i] = pow(Ts, i); /* d^(j) Ts^j */
    for (i = 0; i < Np; i++) {
      k->wstart[i] = n;
      for (c = 0; c <= Np; c++)
        if (W1[i * (Np + 1) + c] != 0.0 || W2[i * (Np + 1) + c] != 0.0) {
          k->w1[n] = W1[i * (Np + 1) + c];
          k->w2[n] = W2[i * (Np + 1) + c];
          k->wcol[n++] = c;
        }
    }
    k->wstart[Np] = n;
  } else {
    ok = 0;
  }
  k->arg = calloc(sa > 6 ? sa : 6, sizeof(double*));
  k->res = calloc(sr > 1 ? sr : 1, sizeof(double*));
  k->iw = calloc(si > 0 ? si : 1, sizeof(int));
  k->w = calloc(sw > 0 ? sw : 1, sizeof(double));
  if (!ok || !k->arg || !k->res || !k->iw || !k->w) {
    flatmpc_residual_free(k);
    return NULL;
  }
  return k;
}

void flatmpc_residual_ranges(flatmpc_residual_t* k, const double* Gr) {
  int j, cols = k->Np * k->nx;
  for (j = 0; j < k->NU; j++) {
    const double* g = Gr + (long)j * cols;
    int lo = 0, hi = cols;
    while (lo < cols && g[lo] == 0.0) lo++;
    while (hi > lo && g[hi - 1] == 0.0) hi--;
    k->glo[j] = lo;
    k->ghi[j] = hi;
  }
}

/* y = W v (W rows x cols, row-major), each sum from 0 in the order of the columns: four rows at a time, so
 * that four independent sums share the loop (the same result as one row after the other). Row j's nonzero
 * columns are within [lo[j], hi[j]): the sum runs over the union of the four rows' (the terms outside it are
 * exact zeros, the same sums). */
static void res_matvec(const double* W, int rows, int cols, const int* lo, const int* hi, const double* v,
                       double* y) {
  int j = 0, n;
  for (; j + 4 <= rows; j += 4) {
    const double *w0 = W + (long)j * cols, *w1 = w0 + cols, *w2 = w1 + cols, *w3 = w2 + cols;
    int b = lo[j], e = hi[j], i;
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    for (i = j + 1; i < j + 4; i++) {
      if (lo[i] < b) b = lo[i];
      if (hi[i] > e) e = hi[i];
    }
    for (n = b; n < e; n++) {
      s0 += w0[n] * v[n];
      s1 += w1[n] * v[n];
      s2 += w2[n] * v[n];
      s3 += w3[n] * v[n];
    }
    y[j] = s0;
    y[j + 1] = s1;
    y[j + 2] = s2;
    y[j + 3] = s3;
  }
  for (; j < rows; j++) {
    const double* w = W + (long)j * cols;
    double s = 0.0;
    for (n = lo[j]; n < hi[j]; n++) s += w[n] * v[n];
    y[j] = s;
  }
}

int flatmpc_residual_eval(flatmpc_residual_t* k, const double* X, const double* U, const double* V,
                          const double* Dall, const double* Ad, const double* Bd, const double* E1,
                          const double* E2, const double* Gr, double* Zr, double* g) {
  int i, j, a, b, c, n, nx = RES_NX(k), nu = RES_NU(k), nb = RES_NB(k), nd = k->nd, Np = k->Np, K = k->K, na = 0;
  int finite = 1;
  double chk = 0.0;
  for (c = 0; c < (Np + 1) * nb; c++) chk += Dall[c] - Dall[c];
  if (chk != 0.0) return 0; /* (also NaN) a non-finite dbar: a non-finite residual */
  /* a1, a2: the move of every dbar entry over each sample (over W1's and W2's nonzero columns: the sums
   * of all columns, the others adding exact zeros to them) */
  for (i = 0; i < Np; i++)
    for (b = 0; b < nb; b++) {
      double s1 = 0.0, s2 = 0.0;
      for (n = k->wstart[i]; n < k->wstart[i + 1]; n++) {
        c = k->wcol[n];
        s1 += k->w1[n] * Dall[c * nb + b];
        s2 += k->w2[n] * Dall[c * nb + b];
      }
      k->A1[i * nb + b] = s1;
      k->A2[i * nb + b] = s2;
    }
  k->arg[na++] = X; /* X (nx, Np) column-major = (Np, nx) row-major */
  k->arg[na++] = U;
  if (nd && K) { /* d^(j) Ts^j at both ends of every stage: (nd, Np K) column-major, stage i's column i K + j */
    for (i = 0; i < Np; i++)
      for (j = 0; j < K; j++) {
        double tj = k->tpow[j];
        for (a = 0; a < nd; a++) {
          k->D0[(i * K + j) * nd + a] = Dall[i * nb + j * nd + a] * tj;
          k->D1[(i * K + j) * nd + a] = Dall[(i + 1) * nb + j * nd + a] * tj;
        }
      }
    k->arg[na++] = k->D0;
    k->arg[na++] = k->D1;
  } else if (nd) {
    for (i = 0; i < Np; i++)
      for (a = 0; a < nd; a++) {
        k->D0[i * nd + a] = Dall[i * nb + a];
        k->D1[i * nd + a] = k->A1[i * nb + a];
        k->D2[i * nd + a] = k->A2[i * nb + a];
      }
    k->arg[na++] = k->D0;
    k->arg[na++] = k->D1;
    k->arg[na++] = k->D2;
  }
  k->arg[na++] = k->p;
  k->res[0] = k->Xn;
  flatmpc_res_sample(k->arg, k->res, k->iw, k->w, 0);
  for (i = 0; i < Np; i++) {
    double* zbar = k->zbar;
    double* zex = k->zex;
    for (a = 0; a < nx; a++) {
      double sb = k->z0[a], se = k->z0[a];
      for (b = 0; b < nx; b++) {
        sb += k->M[a * nx + b] * X[i * nx + b];
        se += k->M[a * nx + b] * k->Xn[i * nx + b];
      }
      for (b = 0; b < nb; b++) {
        sb += k->N[a * nb + b] * Dall[i * nb + b];
        se += k->N[a * nb + b] * Dall[(i + 1) * nb + b];
      }
      zbar[a] = sb;
      zex[a] = se;
    }
    for (a = 0; a < nx; a++) {
      double m = 0.0;
      const double* ad = Ad + ((long)i * nx + a) * nx;
      const double* bd = Bd + ((long)i * nx + a) * nu;
      const double* e1 = E1 + ((long)i * nx + a) * nb;
      const double* e2 = E2 + ((long)i * nx + a) * nb;
      for (b = 0; b < nx; b++) m += ad[b] * zbar[b];
      for (b = 0; b < nu; b++) m += bd[b] * V[i * nu + b];
      for (b = 0; b < nb; b++) m += e1[b] * k->A1[i * nb + b] + e2[b] * k->A2[i * nb + b];
      k->r[i * nx + a] = zex[a] - m;
      finite &= (k->r[i * nx + a] - k->r[i * nx + a] == 0.0);
    }
  }
  if (!finite) return 0;
  memcpy(Zr, k->r, sizeof(double) * nx);
  for (i = 1; i < Np; i++)
    for (a = 0; a < nx; a++) {
      double s = k->r[i * nx + a];
      const double* ad = Ad + ((long)i * nx + a) * nx;
      for (b = 0; b < nx; b++) s += ad[b] * Zr[(i - 1) * nx + b];
      Zr[i * nx + a] = s;
    }
  res_matvec(Gr, k->NU, Np * nx, k->glo, k->ghi, Zr, g);
  return 1;
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif
