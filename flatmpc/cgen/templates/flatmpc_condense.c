/* flatmpc_condense: see flatmpc_condense.h. Mirrors hold_expm.HoldExponential.discretize (through the
 * phi functions of the chain's block, the same exponential), prediction._condense and
 * rows._build_state_rows(rescale=False) of the Python step. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "flatmpc_condense.h"

/* GCC: this file's short fixed-size loops vectorized (measured on highway_bump's sizes, gcc 12, 2-core EPYC
 * at load ~5: the hold 11.3 -> 7.9 us, the condensing 30.4 -> 24.1 us against -O2 alone, for 0.2 s more
 * compile; -O3 gives 5.9 and 21.8 us for 1.0 s more); the rest of a translation unit keeps its flags */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("O2", "tree-loop-vectorize")
/* the hold's small products at -O3 (the hold 9.0 -> 6.4 us on highway_bump's sizes, +0.1 s compile) */
#define CD_HOT __attribute__((optimize("O3")))
#else
#define CD_HOT
#endif

#define CD_DEGREE 16   /* Taylor degree of phi3 on ||Y||_1 <= 1: remainder below 1 / 20! */
/* FLATMPC_CD_NX, _NU, _NB (defined before this file, optional): the sizes known when compiling, the small
 * products unrolled */
#ifdef FLATMPC_CD_NX
#define CD_N(k) FLATMPC_CD_NX
#else
#define CD_N(k) ((k)->nx)
#endif
#ifdef FLATMPC_CD_NU
#define CD_NU(k) FLATMPC_CD_NU
#else
#define CD_NU(k) ((k)->nu)
#endif
#ifdef FLATMPC_CD_NB
#define CD_NB(k) FLATMPC_CD_NB
#else
#define CD_NB(k) ((k)->nb)
#endif
#define CD_REBALANCE_GAIN 1024.0 /* hold_expm.REBALANCE_GAIN: a re-balancing taken where it saves ten doublings */
#define CD_MAX_SQUARINGS 1100 /* beyond it the exponential overflows anyway (and is refused as not finite) */

struct flatmpc_condense {
  int nx, nu, nb, Np, NU, nq, nc, preview, msym; /* msym: every Mg_i symmetric (then Mh_i = Mg_i) */
  double Ts, cost;
  double *A, *B, *d, *S, *Dr, *Q3, *R, *Cz, *Cv, *Cd, *q0, *Wq, *W1, *W2, *Dv, *a, *rs, *xc;
  int has_xc; /* xc not all zero: gx_i = S' Q3_i' xc (Np*nx) enters g0 */
  double* gx;
  double inv_fact[CD_DEGREE + 4];
  /* the hold's work: nx x nx matrices, and two nx x nu */
  double *M, *Y, *ds, *fb, *P0, *P1, *P2, *P3, *Q0, *Q1, *Q2, *Q3w, *T1, *T2;
  /* the condensing's work */
  double *QW, *SPhi, *H, *F, *G, *Gd, *g0, *Lam, *Lnext, *L1, *L2, *LT1, *LT2;
  /* the last _hold's factors E1_i = Th1_i Kdh_i, E2_i = Th2_i Kdh_i (Th: nx x nu per stage), for _run_held */
  double *Th1, *Th2, *Kdh;
  int held;
  /* the cost per stage in z, the quantities folded in (_new): Mg_i = S' Q3_i' S + Cz' Wq' Cz (i < Np - 1),
   * Mh_i its symmetric part, MD_i = S' Q3_i' Dr + Cz' Wq' Cd (i < Np - 1); Vz = Cv' Wq' Cz, Vd = Cv' Wq' Cd,
   * Nh = sym part of Cz' Wq' Cv, Rh = sym(R) + sym(Cv' Wq' Cv), gz = Cz' Wq' q0, gv = Cv' Wq' q0 */
  double *Mg, *Mh, *MD, *Vz, *Vd, *Nh, *Rh, *gz, *gv;
};

static double* cd_copy(const double* src, long n, int* ok) {
  double* p = calloc(n > 0 ? n : 1, sizeof(double));
  if (!p) {
    *ok = 0;
    return NULL;
  }
  if (src && n > 0) memcpy(p, src, sizeof(double) * n);
  return p;
}

void flatmpc_condense_free(flatmpc_condense_t* k) {
  if (!k) return;
  free(k->A); free(k->B); free(k->d); free(k->S); free(k->Dr); free(k->Q3); free(k->R); free(k->Cz); free(k->Cv);
  free(k->Cd); free(k->q0); free(k->Wq); free(k->W1); free(k->W2); free(k->Dv); free(k->a); free(k->rs);
  free(k->xc); free(k->gx);
  free(k->M); free(k->Y); free(k->ds); free(k->fb); free(k->P0); free(k->P1); free(k->P2); free(k->P3); free(k->Q0); free(k->Q1);
  free(k->Q2); free(k->Q3w); free(k->T1); free(k->T2);
  free(k->Mg); free(k->Mh); free(k->MD); free(k->Vz); free(k->Vd); free(k->Nh); free(k->Rh); free(k->gz);
  free(k->gv);
  free(k->QW); free(k->SPhi); free(k->H); free(k->F); free(k->G); free(k->Gd);
  free(k->g0); free(k->Lam); free(k->Lnext); free(k->L1); free(k->L2); free(k->LT1); free(k->LT2);
  free(k->Th1); free(k->Th2); free(k->Kdh);
  free(k);
}

/* x' Y (rows x cols matrices, Y (r x cols)): out (xc x cols) += X' W' Y with W (r x r), X (r x xc); used for
 * the folded stage costs below (construction only) */
static void cd_quad(int r, int xc, int cols, const double* X, const double* W, const double* Y, double* out) {
  int a, b, i, j;
  for (i = 0; i < xc; i++)
    for (j = 0; j < cols; j++) {
      double s = 0.0;
      for (a = 0; a < r; a++)
        for (b = 0; b < r; b++) s += X[(long)a * xc + i] * W[(long)b * r + a] * Y[(long)b * cols + j];
      out[(long)i * cols + j] += s;
    }
}

/* the stage costs in z with the weighted quantities folded in (struct comment); Cd's terms only when previewed */
static void cd_stage_costs(flatmpc_condense_t* k) {
  const int nx = k->nx, nu = k->nu, nb = k->nb, Np = k->Np, nq = k->nq, cd = k->preview && nb;
  const long n2 = (long)nx * nx;
  int i, a, b;
  k->msym = 1;
  for (i = 0; i < Np; i++) {
    double *Mg = k->Mg + i * n2, *Mh = k->Mh + i * n2, *MD = k->MD + (long)i * nx * nb;
    const double* Q = k->Q3 + i * n2;
    cd_quad(nx, nx, nx, k->S, Q, k->S, Mg);
    cd_quad(nx, nx, nb, k->S, Q, k->Dr, MD);
    if (k->has_xc) cd_quad(nx, nx, 1, k->S, Q, k->xc, k->gx + (long)i * nx);
    if (i + 1 < Np && nq) {
      cd_quad(nq, nx, nx, k->Cz, k->Wq, k->Cz, Mg);
      if (cd) cd_quad(nq, nx, nb, k->Cz, k->Wq, k->Cd, MD);
    }
    for (a = 0; a < nx; a++)
      for (b = 0; b < nx; b++) {
        Mh[(long)a * nx + b] = 0.5 * (Mg[(long)a * nx + b] + Mg[(long)b * nx + a]);
        if (Mg[(long)a * nx + b] != Mg[(long)b * nx + a]) k->msym = 0;
      }
  }
  for (a = 0; a < nu; a++)
    for (b = 0; b < nu; b++) k->Rh[(long)a * nu + b] = 0.5 * (k->R[(long)a * nu + b] + k->R[(long)b * nu + a]);
  if (!nq) return;
  cd_quad(nq, nu, nx, k->Cv, k->Wq, k->Cz, k->Vz);
  if (cd) cd_quad(nq, nu, nb, k->Cv, k->Wq, k->Cd, k->Vd);
  {
    double *CzWCv = k->QW, *CvWCv = k->SPhi; /* work buffers (nx NU >= nx nu, nx nx >= nu nu) */
    memset(CzWCv, 0, sizeof(double) * nx * nu);
    memset(CvWCv, 0, sizeof(double) * nu * nu);
    cd_quad(nq, nx, nu, k->Cz, k->Wq, k->Cv, CzWCv);
    cd_quad(nq, nu, nu, k->Cv, k->Wq, k->Cv, CvWCv);
    for (a = 0; a < nx; a++)
      for (b = 0; b < nu; b++) k->Nh[(long)a * nu + b] = 0.5 * (CzWCv[(long)a * nu + b] + k->Vz[(long)b * nx + a]);
    for (a = 0; a < nu; a++)
      for (b = 0; b < nu; b++) k->Rh[(long)a * nu + b] += 0.5 * (CvWCv[(long)a * nu + b] + CvWCv[(long)b * nu + a]);
  }
  cd_quad(nq, nx, 1, k->Cz, k->Wq, k->q0, k->gz);
  cd_quad(nq, nu, 1, k->Cv, k->Wq, k->q0, k->gv);
}

flatmpc_condense_t* flatmpc_condense_new(int nx, int nu, int nb, int Np, int nq, int nc, int preview,
                                         const double* A, const double* B, const double* d, double Ts,
                                         const double* S, const double* Dr, const double* Q3, const double* R,
                                         const double* Cz, const double* Cv, const double* Cd, const double* q0,
                                         const double* Wq, const double* W1, const double* W2, const double* Dv,
                                         double cost_scale, const double* a, const double* rs,
                                         const double* xc) {
  int ok = 1, j, NU = Np * nu;
  long n2 = (long)nx * nx;
  flatmpc_condense_t* k = calloc(1, sizeof(flatmpc_condense_t));
  if (!k) return NULL;
  k->nx = nx; k->nu = nu; k->nb = nb; k->Np = Np; k->NU = NU; k->nq = nq; k->nc = nc; k->preview = preview;
  k->Ts = Ts; k->cost = cost_scale;
  k->inv_fact[0] = 1.0;
  for (j = 1; j < CD_DEGREE + 4; j++) k->inv_fact[j] = k->inv_fact[j - 1] / (double)j;
  k->A = cd_copy(A, n2, &ok);
  k->B = cd_copy(B, (long)nx * nu, &ok);
  k->d = cd_copy(d, nx, &ok);
  k->S = cd_copy(S, n2, &ok);
  k->Dr = cd_copy(Dr, (long)nx * nb, &ok);
  k->Q3 = cd_copy(Q3, (long)Np * n2, &ok);
  k->R = cd_copy(R, (long)nu * nu, &ok);
  k->Cz = cd_copy(Cz, (long)nq * nx, &ok);
  k->Cv = cd_copy(Cv, (long)nq * nu, &ok);
  k->Cd = cd_copy(Cd, (long)nq * nb, &ok);
  k->q0 = cd_copy(q0, nq, &ok);
  k->Wq = cd_copy(Wq, (long)nq * nq, &ok);
  k->W1 = cd_copy(W1, (long)Np * (Np + 1), &ok);
  k->W2 = cd_copy(W2, (long)Np * (Np + 1), &ok);
  k->Dv = cd_copy(Dv, NU, &ok);
  k->a = cd_copy(a, (long)nc * nx, &ok);
  k->rs = cd_copy(rs, (long)Np * nc, &ok);
  k->xc = cd_copy(xc, nx, &ok);
  k->gx = cd_copy(NULL, (long)Np * nx, &ok);
  for (j = 0; ok && j < nx; j++)
    if (k->xc[j] != 0.0) k->has_xc = 1;
  k->M = cd_copy(NULL, n2, &ok); k->Y = cd_copy(NULL, n2, &ok);
  k->ds = cd_copy(NULL, nx, &ok); k->fb = cd_copy(NULL, nx, &ok);
  k->P0 = cd_copy(NULL, n2, &ok); k->P1 = cd_copy(NULL, n2, &ok);
  k->P2 = cd_copy(NULL, n2, &ok); k->P3 = cd_copy(NULL, n2, &ok);
  k->Q0 = cd_copy(NULL, n2, &ok); k->Q1 = cd_copy(NULL, n2, &ok);
  k->Q2 = cd_copy(NULL, n2, &ok); k->Q3w = cd_copy(NULL, n2, &ok);
  k->T1 = cd_copy(NULL, (long)nx * nu, &ok); k->T2 = cd_copy(NULL, (long)nx * nu, &ok);
  k->QW = cd_copy(NULL, (long)nx * NU, &ok);
  k->Mg = cd_copy(NULL, (long)Np * n2, &ok);
  k->Mh = cd_copy(NULL, (long)Np * n2, &ok);
  k->MD = cd_copy(NULL, (long)Np * nx * nb, &ok);
  k->Vz = cd_copy(NULL, (long)nu * nx, &ok);
  k->Vd = cd_copy(NULL, (long)nu * nb, &ok);
  k->Nh = cd_copy(NULL, (long)nx * nu, &ok);
  k->Rh = cd_copy(NULL, (long)nu * nu, &ok);
  k->gz = cd_copy(NULL, nx, &ok);
  k->gv = cd_copy(NULL, nu, &ok);
  k->SPhi = cd_copy(NULL, n2, &ok);
  k->H = cd_copy(NULL, (long)NU * NU, &ok);
  k->F = cd_copy(NULL, (long)NU * nx, &ok);
  k->G = cd_copy(NULL, (long)NU * Np * nb, &ok);
  k->Gd = cd_copy(NULL, (long)NU * nb, &ok);
  k->g0 = cd_copy(NULL, NU, &ok);
  k->Lam = cd_copy(NULL, (long)NU * nx, &ok);
  k->Lnext = cd_copy(NULL, (long)NU * nx, &ok);
  k->L1 = cd_copy(NULL, (long)NU * nb, &ok);
  k->L2 = cd_copy(NULL, (long)NU * nb, &ok);
  k->LT1 = cd_copy(NULL, (long)NU * nu, &ok);
  k->LT2 = cd_copy(NULL, (long)NU * nu, &ok);
  k->Th1 = cd_copy(NULL, (long)Np * nx * nu, &ok);
  k->Th2 = cd_copy(NULL, (long)Np * nx * nu, &ok);
  k->Kdh = cd_copy(NULL, (long)Np * nu * nb, &ok);
  if (!ok) {
    flatmpc_condense_free(k);
    return NULL;
  }
  cd_stage_costs(k);
  return k;
}

/* C (n x n) = X Y (no aliasing) */
CD_HOT static inline void cd_mm(const int n, const double* X, const double* Y, double* C) {
  int i, j, l;
  for (i = 0; i < n; i++) {
    double* c = C + (long)i * n;
    for (j = 0; j < n; j++) c[j] = 0.0;
    for (l = 0; l < n; l++) {
      const double x = X[(long)i * n + l];
      const double* y = Y + (long)l * n;
      for (j = 0; j < n; j++) c[j] += x * y[j];
    }
  }
}

/* the largest column 1-norm of Y (n x n) */
CD_HOT static double cd_norm1(const int n, const double* Y) {
  int i, j;
  double norm = 0.0;
  for (j = 0; j < n; j++) {
    double c = 0.0;
    for (i = 0; i < n; i++) c += fabs(Y[(long)i * n + j]);
    if (c > norm) norm = c;
  }
  return norm;
}

/* Y <- F^-1 Y F in place, F = diag(f) powers of two (f starts at ones): Parlett and Reinsch's iteration on each
 * row's off-diagonal 1-norm against its column's, as hold_expm.balance_powers_of_two (exact in floating point) */
static void cd_balance(const int n, double* Y, double* f) {
  int i, j, sweep, moved = 1;
  for (sweep = 0; sweep < 30 && moved; sweep++) {
    moved = 0;
    for (i = 0; i < n; i++) {
      double c = 0.0, r = 0.0, g;
      int e;
      for (j = 0; j < n; j++)
        if (j != i) {
          c += fabs(Y[(long)j * n + i]);
          r += fabs(Y[(long)i * n + j]);
        }
      if (!(c > 0.0 && r > 0.0) || !(c - c == 0.0) || !(r - r == 0.0)) continue;
      e = (int)lround(0.5 * log2(r / c));
      if (e == 0) continue;
      g = ldexp(1.0, e);
      if (!(c * g + r / g < 0.95 * (c + r))) continue;
      for (j = 0; j < n; j++) {
        Y[(long)j * n + i] *= g;
        Y[(long)i * n + j] /= g;
      }
      f[i] *= g;
      moved = 1;
    }
  }
}

/* P0..P3 = phi_0..phi_3 of Y (n x n, balanced), scaled and doubled; returns the doublings (-1: not finite) */
CD_HOT static int cd_phis(flatmpc_condense_t* k, double* Y) {
  const int n = CD_N(k);
  int i, s = 0, step;
  long n2 = (long)n * n;
  double norm = cd_norm1(n, Y), *t;
  double *P0 = k->P0, *P1 = k->P1, *P2 = k->P2, *P3 = k->P3;
  if (!(norm - norm == 0.0)) return -1;
  if (norm > 1.0) {
    s = (int)ceil(log2(norm));
    if (s > CD_MAX_SQUARINGS) s = CD_MAX_SQUARINGS;
    for (i = 0; i < n2; i++) Y[i] = ldexp(Y[i], -s);
  }
  /* phi3 = sum_j c_j Y^j, c_j = 1 / (j + 3)!, j = 0..CD_DEGREE = 16 (Paterson-Stockmeyer in Y^4: Y^2, Y^3,
   * Y^4 and four products, phi3 = B0 + Y^4 (B1 + Y^4 (B2 + Y^4 (B3 + Y^4 c_16))), B_i = sum_r c_(4i+r) Y^r) */
  {
    double *Y2 = k->Q1, *Y3 = k->Q2, *Y4 = k->Q3w, *acc = P3, *tmp = k->Q0;
    const double* c = k->inv_fact + 3;
    int blk;
    cd_mm(n, Y, Y, Y2);
    cd_mm(n, Y2, Y, Y3);
    cd_mm(n, Y2, Y2, Y4);
    for (i = 0; i < n2; i++) acc[i] = 0.0;
    for (i = 0; i < n; i++) acc[(long)i * n + i] = c[16];
    for (blk = 3; blk >= 0; blk--) {
      cd_mm(n, Y4, acc, tmp);
      for (i = 0; i < n2; i++) tmp[i] += c[4 * blk + 1] * Y[i] + c[4 * blk + 2] * Y2[i] + c[4 * blk + 3] * Y3[i];
      for (i = 0; i < n; i++) tmp[(long)i * n + i] += c[4 * blk];
      t = acc; acc = tmp; tmp = t;
    }
    P3 = acc;
    k->Q0 = tmp;
  }
  cd_mm(n, Y, P3, P2);
  for (i = 0; i < n; i++) P2[(long)i * n + i] += 0.5;
  cd_mm(n, Y, P2, P1);
  for (i = 0; i < n; i++) P1[(long)i * n + i] += 1.0;
  if (s) { /* phi0 enters the doublings only (the hold takes phi1..phi3) */
    cd_mm(n, Y, P1, P0);
    for (i = 0; i < n; i++) P0[(long)i * n + i] += 1.0;
  }
  /* phi_k(2X) = 2^-k (phi0 phi_k + sum_{j=1..k} phi_j / (k - j)!) */
  for (step = 0; step < s; step++) {
    cd_mm(n, P0, P3, k->Q3w);
    cd_mm(n, P0, P2, k->Q2);
    cd_mm(n, P0, P1, k->Q1);
    cd_mm(n, P0, P0, k->Q0);
    for (i = 0; i < n2; i++) {
      k->Q3w[i] = 0.125 * (k->Q3w[i] + 0.5 * P1[i] + P2[i] + P3[i]);
      k->Q2[i] = 0.25 * (k->Q2[i] + P1[i] + P2[i]);
      k->Q1[i] = 0.5 * (k->Q1[i] + P1[i]);
    }
    t = P0; P0 = k->Q0; k->Q0 = t;
    t = P1; P1 = k->Q1; k->Q1 = t;
    t = P2; P2 = k->Q2; k->Q2 = t;
    t = P3; P3 = k->Q3w; k->Q3w = t;
  }
  k->P0 = P0; k->P1 = P1; k->P2 = P2; k->P3 = P3;
  return s;
}

/* the stage holds of stages 0 .. n - 1 (flatmpc_condense_hold for n = Np) */
CD_HOT static int cd_hold(flatmpc_condense_t* k, int n, const double* K, const double* Kd, double* Ad, double* Bd,
                          double* E1, double* E2, int* squarings) {
  const int nx = CD_N(k), nu = CD_NU(k), nb = CD_NB(k);
  int i, r, c, u, ok = 1;
  long n2 = (long)nx * nx;
  const double Ts = k->Ts, *d = k->d;
  *squarings = 0;
  if (nb) memcpy(k->Kdh, Kd, sizeof(double) * n * nu * nb);
  for (i = 0; i < n; i++) {
    const double *Ki = K + (long)i * nu * nx, *Kdi = Kd + (long)i * nu * nb;
    double *Adi = Ad + (long)i * n2, *Bdi = Bd + (long)i * nx * nu;
    double *E1i = E1 + (long)i * nx * nb, *E2i = E2 + (long)i * nx * nb;
    int s;
    /* Y = D^-1 (A + B K_i) Ts D */
    for (r = 0; r < nx; r++)
      for (c = 0; c < nx; c++) {
        double m = k->A[(long)r * nx + c];
        for (u = 0; u < nu; u++) m += k->B[(long)r * nu + u] * Ki[(long)u * nx + c];
        k->Y[(long)r * nx + c] = m * Ts * d[c] / d[r];
      }
    /* the constructed balancing can be far off at the plan's K (a valve's position gain 1e4 where it was chosen
     * at 0: balanced norms of 1e13 for an exponential near the identity, and the doublings then amplify the
     * rounding): the stage re-balanced where that lowers the norm the doublings cover by CD_REBALANCE_GAIN */
    for (r = 0; r < nx; r++) k->ds[r] = d[r];
    {
      const double norm = cd_norm1(nx, k->Y);
      if (norm > 1.0 && norm - norm == 0.0) {
        memcpy(k->M, k->Y, sizeof(double) * n2);
        for (r = 0; r < nx; r++) k->fb[r] = 1.0;
        cd_balance(nx, k->M, k->fb);
        if (cd_norm1(nx, k->M) * CD_REBALANCE_GAIN < norm) {
          memcpy(k->Y, k->M, sizeof(double) * n2);
          for (r = 0; r < nx; r++) k->ds[r] = d[r] * k->fb[r];
        }
      }
    }
    s = cd_phis(k, k->Y);
    if (s < 0) {
      ok = 0;
      continue;
    }
    if (s > *squarings) *squarings = s;
    /* back to the chain's units: phi_k(X) = D phi_k(Y) D^-1 */
    for (r = 0; r < nx; r++)
      for (c = 0; c < nx; c++) {
        const double f = k->ds[r] / k->ds[c];
        k->P1[(long)r * nx + c] *= f;
        k->P2[(long)r * nx + c] *= f;
        k->P3[(long)r * nx + c] *= f;
      }
    /* Ad = I + Ts phi1 A, Bd = Ts phi1 B, T1 = Ts phi2 B, T2 = 2 Ts phi3 B */
    for (r = 0; r < nx; r++) {
      for (c = 0; c < nx; c++) {
        double sum = 0.0;
        int l;
        for (l = 0; l < nx; l++) sum += k->P1[(long)r * nx + l] * k->A[(long)l * nx + c];
        Adi[(long)r * nx + c] = (r == c ? 1.0 : 0.0) + Ts * sum;
      }
      for (u = 0; u < nu; u++) {
        double s1 = 0.0, s2 = 0.0, s3 = 0.0;
        int l;
        for (l = 0; l < nx; l++) {
          const double b = k->B[(long)l * nu + u];
          s1 += k->P1[(long)r * nx + l] * b;
          s2 += k->P2[(long)r * nx + l] * b;
          s3 += k->P3[(long)r * nx + l] * b;
        }
        Bdi[(long)r * nu + u] = Ts * s1;
        k->T1[(long)r * nu + u] = Ts * s2;
        k->T2[(long)r * nu + u] = 2.0 * Ts * s3;
        k->Th1[((long)i * nx + r) * nu + u] = Ts * s2;
        k->Th2[((long)i * nx + r) * nu + u] = 2.0 * Ts * s3;
      }
      for (c = 0; c < nb; c++) {
        double s1 = 0.0, s2 = 0.0;
        for (u = 0; u < nu; u++) {
          s1 += k->T1[(long)r * nu + u] * Kdi[(long)u * nb + c];
          s2 += k->T2[(long)r * nu + u] * Kdi[(long)u * nb + c];
        }
        E1i[(long)r * nb + c] = s1;
        E2i[(long)r * nb + c] = s2;
      }
    }
    for (r = 0; r < n2; r++) ok &= (Adi[r] - Adi[r] == 0.0);
    for (r = 0; r < nx * nu; r++) ok &= (Bdi[r] - Bdi[r] == 0.0);
  }
  k->held = ok;
  return ok;
}

CD_HOT int flatmpc_condense_hold(flatmpc_condense_t* k, const double* K, const double* Kd, double* Ad,
                                 double* Bd, double* E1, double* E2, int* squarings) {
  return cd_hold(k, k->Np, K, Kd, Ad, Bd, E1, E2, squarings);
}

int flatmpc_condense_hold_once(flatmpc_condense_t* k, const double* K, const double* Kd, double* Ad, double* Bd,
                               double* E1, double* E2, int* squarings) {
  const int nx = CD_N(k), nu = CD_NU(k), nb = CD_NB(k), Np = k->Np;
  int i, ok = cd_hold(k, 1, K, Kd, Ad, Bd, E1, E2, squarings);
  for (i = 1; i < Np; i++) { /* the same hold at every stage, its factors with it */
    if (nb) memcpy(k->Kdh + (long)i * nu * nb, k->Kdh, sizeof(double) * nu * nb);
    memcpy(Ad + (long)i * nx * nx, Ad, sizeof(double) * nx * nx);
    memcpy(Bd + (long)i * nx * nu, Bd, sizeof(double) * nx * nu);
    if (nb) {
      memcpy(E1 + (long)i * nx * nb, E1, sizeof(double) * nx * nb);
      memcpy(E2 + (long)i * nx * nb, E2, sizeof(double) * nx * nb);
    }
    memcpy(k->Th1 + (long)i * nx * nu, k->Th1, sizeof(double) * nx * nu);
    memcpy(k->Th2 + (long)i * nx * nu, k->Th2, sizeof(double) * nx * nu);
  }
  return ok;
}

/* _run and _run_held (flatmpc_condense.h); held: the drift's terms through the last _hold's factors */
CD_HOT static int cd_run(flatmpc_condense_t* k, const double* Ad, const double* Bd, const double* E1, const double* E2,
                  double* Phi, double* Psi, double* W3, double* Hs, double* Fs, double* Gs, double* Gds,
                  double* g0s, double* Gr, double* Kz, double* Astate, int held) {
  const int nx = CD_N(k), nu = CD_NU(k), nb = CD_NB(k), Np = k->Np, NU = k->NU, nq = k->nq, nc = k->nc;
  const long n2 = (long)nx * nx, GX = (long)Np * nx, GB = (long)Np * nb;
  const double *S = k->S, *Dv = k->Dv;
  double *H = k->H, *F = k->F, *G = k->G, *Gd = k->Gd, *g0 = k->g0, *QW = k->QW;
  int i, r, c, b, m, n, q, drift = 0;
  /* Phi_i = Ad_i Phi_(i-1), Psi_i = Ad_i Psi_(i-1) + Bd_i on stage i's columns (condensing.varying_prediction) */
  for (i = 0; i < Np; i++) {
    const double* Ai = Ad + (long)i * n2;
    double *Phii = Phi + (long)i * n2, *Psii = Psi + (long)i * nx * NU;
    const int ci = i * nu;
    if (i == 0) {
      memcpy(Phii, Ai, sizeof(double) * n2);
    } else {
      cd_mm(nx, Ai, Phi + (long)(i - 1) * n2, Phii);
    }
    memset(Psii, 0, sizeof(double) * nx * NU);
    if (i) {
      const double* prev = Psi + (long)(i - 1) * nx * NU;
      for (r = 0; r < nx; r++)
        for (b = 0; b < nx; b++) {
          const double x = Ai[(long)r * nx + b];
          const double* pr = prev + (long)b * NU;
          double* out = Psii + (long)r * NU;
          for (n = 0; n < ci; n++) out[n] += x * pr[n];
        }
    }
    for (r = 0; r < nx; r++)
      for (c = 0; c < nu; c++) Psii[(long)r * NU + ci + c] = Bd[((long)i * nx + r) * nu + c];
  }
  /* whether the drift enters: stage i adds E1_i a1_i + E2_i a2_i (hold.drift_prediction) */
  if (k->preview && nb) {
    for (i = 0; i < Np * nx * nb && !drift; i++) drift = (E1[i] != 0.0 || E2[i] != 0.0);
  }
  /* W3_i = S Psi_i */
  for (i = 0; i < Np; i++) {
    const int ci = (i + 1) * nu;
    const double* Psii = Psi + (long)i * nx * NU;
    double* Wi = W3 + (long)i * nx * NU;
    memset(Wi, 0, sizeof(double) * nx * NU);
    for (r = 0; r < nx; r++)
      for (b = 0; b < nx; b++) {
        const double x = S[(long)r * nx + b];
        for (n = 0; n < ci; n++) Wi[(long)r * NU + n] += x * Psii[(long)b * NU + n];
      }
  }
  memset(H, 0, sizeof(double) * NU * NU);
  memset(F, 0, sizeof(double) * NU * nx);
  memset(G, 0, sizeof(double) * NU * GB);
  if (nb) memset(Gd, 0, sizeof(double) * NU * nb);
  memset(g0, 0, sizeof(double) * NU);
  memset(Gr, 0, sizeof(double) * NU * GX);
  /* the stage costs with the quantities folded in (struct comment), Psi_i's nonzero columns only:
   * H += Psi_i' Mh_i Psi_i (lower triangle), Gr_i = Psi_i' Mg_i + E_(i+1)' Vz, G_i = Psi_i' MD_i + E_(i+1)' Vd
   * (E_k: v_k's rows), the quantities' cross terms of z_k and v_k in H (Nh), their constant g0 */
  for (i = 0; i < Np; i++) {
    const int ci = (i + 1) * nu;
    const double *Mh = k->Mh + (long)i * n2, *Mg = k->Mg + (long)i * n2, *MD = k->MD + (long)i * nx * nb;
    const double* Psii = Psi + (long)i * nx * NU;
    for (r = 0; r < nx; r++) { /* QW = Mh_i Psi_i */
      double* out = QW + (long)r * NU;
      for (n = 0; n < ci; n++) out[n] = 0.0;
      for (b = 0; b < nx; b++) {
        const double x = Mh[(long)r * nx + b];
        const double* pr = Psii + (long)b * NU;
        if (x == 0.0) continue;
        for (n = 0; n < ci; n++) out[n] += x * pr[n];
      }
    }
    for (r = 0; r < nx; r++)
      for (m = 0; m < ci; m++) {
        const double x = Psii[(long)r * NU + m];
        const double* w = QW + (long)r * NU;
        double* h = H + (long)m * NU;
        if (x == 0.0) continue;
        for (n = 0; n <= m; n++) h[n] += x * w[n];
      }
    for (m = 0; m < ci; m++) {
      double* gr = Gr + (long)m * GX + (long)i * nx;
      double* gg = G + (long)m * GB + (long)i * nb;
      if (k->msym) /* Gr_i = Psi_i' Mg_i = (Mh_i Psi_i)' */
        for (c = 0; c < nx; c++) gr[c] = QW[(long)c * NU + m];
      else
        for (c = 0; c < nx; c++) gr[c] = 0.0;
      for (c = 0; c < nb; c++) gg[c] = 0.0;
      for (r = 0; r < nx; r++) {
        const double x = Psii[(long)r * NU + m];
        if (x == 0.0) continue;
        if (!k->msym)
          for (c = 0; c < nx; c++) gr[c] += x * Mg[(long)r * nx + c];
        for (c = 0; c < nb; c++) gg[c] += x * MD[(long)r * nb + c];
      }
    }
    if (k->has_xc) /* x_(i+1) = S Z_i + Dr dbar_(i+1) + xc: g0 += Psi_i' S' Q3_i' xc */
      for (m = 0; m < ci; m++) {
        double sg = 0.0;
        for (r = 0; r < nx; r++) sg += Psii[(long)r * NU + m] * k->gx[(long)i * nx + r];
        g0[m] += sg;
      }
    if (nq && i + 1 < Np) { /* q_(i+1) = Cz Z_i + Cv v_(i+1) (+ Cd dbar_(i+1) + q0) */
      const int v = (i + 1) * nu;
      for (q = 0; q < nu; q++) {
        double* gr = Gr + (long)(v + q) * GX + (long)i * nx;
        double* gg = G + (long)(v + q) * GB + (long)i * nb;
        for (c = 0; c < nx; c++) gr[c] = k->Vz[(long)q * nx + c];
        for (c = 0; c < nb; c++) gg[c] = k->Vd[(long)q * nb + c];
        for (m = 0; m < ci; m++) { /* H[v_(i+1), m] = Nh' Psi_i[:, m] */
          double sh = 0.0;
          for (r = 0; r < nx; r++) sh += k->Nh[(long)r * nu + q] * Psii[(long)r * NU + m];
          H[(long)(v + q) * NU + m] += sh;
        }
      }
      for (m = 0; m < ci; m++) {
        double sg = 0.0;
        for (r = 0; r < nx; r++) sg += Psii[(long)r * NU + m] * k->gz[r];
        g0[m] += sg;
      }
    }
  }
  if (nq) { /* q_0 = Cz z + Cv v_0 (+ Cd dbar + q0): F and Gd of v_0; every v_k's constant */
    for (q = 0; q < nu; q++) {
      for (c = 0; c < nx; c++) F[(long)q * nx + c] += k->Vz[(long)q * nx + c];
      for (c = 0; c < nb; c++) Gd[(long)q * nb + c] += k->Vd[(long)q * nb + c];
    }
    for (i = 0; i < Np; i++)
      for (q = 0; q < nu; q++) g0[i * nu + q] += k->gv[q];
  }
  /* F += sum_i Gr_i Phi_i and the drift's Gd, G += sum_i Gr_i Pd_i, Gr_i being every cost term's weight of
   * z(k+i+1) (the stage's and the quantities'), by the adjoint of the chain: Lam_m = sum_(i>=m) Gr_i
   * Ad_i .. Ad_(m+1) (Lam_(Np-1) = Gr_(Np-1), Lam_m = Gr_m + Lam_(m+1) Ad_(m+1)), so that F += Lam_0 Ad_0 and
   * sum_i Gr_i Pd_i = sum_m Lam_m C_m, C_m = E1_m a1_m + E2_m a2_m on stage m's window of [dbar_0 .. dbar_Np] */
  {
    double *Lam = k->Lam, *Ln = k->Lnext, *t;
    int mm;
    for (mm = Np - 1; mm >= 0; mm--) {
      for (m = 0; m < NU; m++) {
        const double* g = Gr + (long)m * GX + (long)mm * nx;
        double* l = Lam + (long)m * nx;
        for (c = 0; c < nx; c++) l[c] = g[c];
        if (mm + 1 < Np) {
          const double* A1 = Ad + (long)(mm + 1) * n2;
          const double* ln = Ln + (long)m * nx;
          for (b = 0; b < nx; b++) {
            const double x = ln[b];
            if (x == 0.0) continue;
            for (c = 0; c < nx; c++) l[c] += x * A1[(long)b * nx + c];
          }
        }
      }
      if (drift && held) { /* Lam_m E_m = (Lam_m Th_m) Kdh_m: rank nu */
        const int jmax = mm + 2 < Np ? mm + 2 : Np;
        const double *t1 = k->Th1 + (long)mm * nx * nu, *t2 = k->Th2 + (long)mm * nx * nu;
        const double* kd = k->Kdh + (long)mm * nu * nb;
        int j, u;
        for (m = 0; m < NU; m++) {
          const double* l = Lam + (long)m * nx;
          for (u = 0; u < nu; u++) {
            double s1 = 0.0, s2 = 0.0;
            for (b = 0; b < nx; b++) {
              s1 += l[b] * t1[(long)b * nu + u];
              s2 += l[b] * t2[(long)b * nu + u];
            }
            k->LT1[(long)m * nu + u] = s1;
            k->LT2[(long)m * nu + u] = s2;
          }
        }
        for (j = mm > 0 ? mm - 1 : 0; j <= jmax; j++) {
          const double w1 = k->W1[(long)mm * (Np + 1) + j], w2 = k->W2[(long)mm * (Np + 1) + j];
          double* dst = j == 0 ? Gd : G + (long)(j - 1) * nb;
          const long stride = j == 0 ? nb : GB;
          if (w1 == 0.0 && w2 == 0.0) continue;
          for (m = 0; m < NU; m++) {
            double* out = dst + (long)m * stride;
            for (u = 0; u < nu; u++) {
              const double cw = w1 * k->LT1[(long)m * nu + u] + w2 * k->LT2[(long)m * nu + u];
              for (c = 0; c < nb; c++) out[c] += cw * kd[(long)u * nb + c];
            }
          }
        }
      } else if (drift) {
        const int jmax = mm + 2 < Np ? mm + 2 : Np;
        const double *e1 = E1 + (long)mm * nx * nb, *e2 = E2 + (long)mm * nx * nb;
        int j;
        for (m = 0; m < NU; m++) {
          const double* l = Lam + (long)m * nx;
          for (c = 0; c < nb; c++) {
            double s1 = 0.0, s2 = 0.0;
            for (b = 0; b < nx; b++) {
              s1 += l[b] * e1[(long)b * nb + c];
              s2 += l[b] * e2[(long)b * nb + c];
            }
            k->L1[(long)m * nb + c] = s1;
            k->L2[(long)m * nb + c] = s2;
          }
        }
        for (j = mm > 0 ? mm - 1 : 0; j <= jmax; j++) {
          const double w1 = k->W1[(long)mm * (Np + 1) + j], w2 = k->W2[(long)mm * (Np + 1) + j];
          if (w1 == 0.0 && w2 == 0.0) continue;
          for (m = 0; m < NU; m++)
            for (c = 0; c < nb; c++) {
              const double v = w1 * k->L1[(long)m * nb + c] + w2 * k->L2[(long)m * nb + c];
              if (j == 0)
                Gd[(long)m * nb + c] += v;
              else
                G[(long)m * GB + (long)(j - 1) * nb + c] += v;
            }
        }
      }
      t = Lam; Lam = Ln; Ln = t;
    }
    /* Ln holds Lam_0 now */
    for (m = 0; m < NU; m++)
      for (c = 0; c < nx; c++) {
        double s = 0.0;
        for (b = 0; b < nx; b++) s += Ln[(long)m * nx + b] * Ad[(long)b * nx + c];
        F[(long)m * nx + c] += s;
      }
  }
  /* Rbar (with the quantities' v_k terms), the symmetric H and the scaled terms (Dv, 1 / cost_scale) */
  for (i = 0; i < Np; i++)
    for (r = 0; r < nu; r++)
      for (c = 0; c <= r; c++) H[((long)i * nu + r) * NU + i * nu + c] += k->Rh[(long)r * nu + c];
  {
    const double ic = 1.0 / k->cost;
    for (m = 0; m < NU; m++) {
      const double dm = Dv[m] * ic;
      for (n = 0; n <= m; n++) {
        const double h = dm * H[(long)m * NU + n] * Dv[n];
        Hs[(long)m * NU + n] = h;
        Hs[(long)n * NU + m] = h;
      }
      for (c = 0; c < nx; c++) Fs[(long)m * nx + c] = dm * F[(long)m * nx + c];
      for (n = 0; n < GB; n++) Gs[(long)m * GB + n] = dm * G[(long)m * GB + n];
      for (c = 0; c < nb; c++) Gds[(long)m * nb + c] = dm * Gd[(long)m * nb + c];
      g0s[m] = dm * g0[m];
      for (n = 0; n < GX; n++) Gr[(long)m * GX + n] *= dm;
    }
  }
  /* the state rows a_c' x_i: Kz = a_c' S Phi_i, Astate = a_c' W3_i scaled by Dv and the fixed row scale */
  for (i = 0; i < Np && nc; i++) {
    const double *Phii = Phi + (long)i * n2, *Wi = W3 + (long)i * nx * NU;
    cd_mm(nx, S, Phii, k->SPhi);
    for (c = 0; c < nc; c++) {
      const long row = (long)i * nc + c;
      const double* ac = k->a + (long)c * nx;
      const double rsc = k->rs[row];
      for (b = 0; b < nx; b++) {
        double s = 0.0;
        for (r = 0; r < nx; r++) s += ac[r] * k->SPhi[(long)r * nx + b];
        Kz[row * nx + b] = s;
      }
      for (n = 0; n < (i + 1) * nu; n++) { /* W3_i's nonzero columns; the rest of the row is zero */
        double s = 0.0;
        for (r = 0; r < nx; r++) s += ac[r] * Wi[(long)r * NU + n];
        Astate[row * NU + n] = s * Dv[n] * rsc;
      }
      for (; n < NU; n++) Astate[row * NU + n] = 0.0;
    }
  }
  return drift;
}

int flatmpc_condense_run(flatmpc_condense_t* k, const double* Ad, const double* Bd, const double* E1,
                         const double* E2, double* Phi, double* Psi, double* W3, double* Hs, double* Fs,
                         double* Gs, double* Gds, double* g0s, double* Gr, double* Kz, double* Astate) {
  return cd_run(k, Ad, Bd, E1, E2, Phi, Psi, W3, Hs, Fs, Gs, Gds, g0s, Gr, Kz, Astate, 0);
}

int flatmpc_condense_run_held(flatmpc_condense_t* k, const double* Ad, const double* Bd, const double* E1,
                              const double* E2, double* Phi, double* Psi, double* W3, double* Hs, double* Fs,
                              double* Gs, double* Gds, double* g0s, double* Gr, double* Kz, double* Astate) {
  return cd_run(k, Ad, Bd, E1, E2, Phi, Psi, W3, Hs, Fs, Gs, Gds, g0s, Gr, Kz, Astate, k->held);
}

void flatmpc_condense_drift(const flatmpc_condense_t* k, const double* Ad, const double* E1, const double* E2,
                            const double* Dall, double* Zd) {
  const int nx = CD_N(k), nb = CD_NB(k), Np = k->Np;
  int i, j, r, b;
  for (i = 0; i < Np; i++) {
    const int j0 = i > 0 ? i - 1 : 0, j1 = i + 2 < Np ? i + 2 : Np;
    const double *Ai = Ad + (long)i * nx * nx, *e1 = E1 + (long)i * nx * nb, *e2 = E2 + (long)i * nx * nb;
    double* zi = Zd + (long)i * nx;
    for (r = 0; r < nx; r++) {
      double s = 0.0;
      if (i)
        for (b = 0; b < nx; b++) s += Ai[(long)r * nx + b] * Zd[(long)(i - 1) * nx + b];
      zi[r] = s;
    }
    for (b = 0; b < nb; b++) {
      double a1 = 0.0, a2 = 0.0;
      for (j = j0; j <= j1; j++) {
        a1 += k->W1[(long)i * (Np + 1) + j] * Dall[(long)j * nb + b];
        a2 += k->W2[(long)i * (Np + 1) + j] * Dall[(long)j * nb + b];
      }
      for (r = 0; r < nx; r++) zi[r] += e1[(long)r * nb + b] * a1 + e2[(long)r * nb + b] * a2;
    }
  }
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif
