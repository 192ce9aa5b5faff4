/* flatmpc_softqp: see flatmpc_softqp.h. The calls a user of the Python wheel makes for soft rows:
 * setup with the soft senses, soft_weights, then update + solve per step. */
#include <string.h>

#include "flatmpc_softqp.h"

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
  flag = flatmpc_daqp_setup(&s->daqp, s->n, nt, s->n, s->H, s->f, s->A, s->bupper, s->blower, s->sense,
                            s->primal_tol, s->iter_limit);
  if (flag < 0) return flag;
  return flatmpc_softqp_penalty(s, q, h) ? flag : FLATMPC_SOFTQP_NO_WEIGHTS;
}

int flatmpc_softqp_solve(flatmpc_softqp_t* s, int mask, double* x, int* iter) {
  double fval;
  return flatmpc_daqp_solve(&s->daqp, mask, x, s->lam, &fval, iter);
}

void flatmpc_softqp_free(flatmpc_softqp_t* s) { flatmpc_daqp_free(&s->daqp); }
