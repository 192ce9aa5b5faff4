/* flatmpc_rows_ref: see flatmpc_rows_ref.h. */
#include "flatmpc_rows_ref.h"

void flatmpc_rows_ref_grad(int nx, int nu, int Np, const double* W3, const double* Q3, const double* S,
                           const double* R, const double* Dv, double cost_scale, const double* Zref,
                           const double* Vref, double* y, double* g) {
  int i, a, b, j, NU = Np * nu;
  double* sz = y + nx;
  for (j = 0; j < NU; j++) g[j] = 0.0;
  for (i = 0; i < Np; i++) {
    const double* zr = Zref + (long)i * nx;
    const double* Q = Q3 + (long)i * nx * nx;
    const int ncol = (i + 1) * nu;
    for (a = 0; a < nx; a++) { /* S Zref_i */
      double s = 0.0;
      for (b = 0; b < nx; b++) s += S[a * nx + b] * zr[b];
      sz[a] = s;
    }
    for (b = 0; b < nx; b++) { /* Q3_i' S Zref_i */
      double s = 0.0;
      for (a = 0; a < nx; a++) s += Q[a * nx + b] * sz[a];
      y[b] = s;
    }
    for (b = 0; b < nx; b++) { /* W3_i' y over the stage's nonzero columns */
      const double* w = W3 + ((long)i * nx + b) * NU;
      const double yb = y[b];
      for (j = 0; j < ncol; j++) g[j] += w[j] * yb;
    }
  }
  for (i = 0; i < Np; i++) /* + blockdiag(R) Vref, then the scaling */
    for (a = 0; a < nu; a++) {
      const long r = (long)i * nu + a;
      double s = g[r];
      for (b = 0; b < nu; b++) s += R[a * nu + b] * Vref[(long)i * nu + b];
      g[r] = -(Dv[r] * s) / cost_scale;
    }
}
