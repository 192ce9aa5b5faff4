/* flatmpc_nl_step: see flatmpc_nl_step.h. Mirrors controllers/mpc_df/iterated.py (iterate, _iterate_chain,
 * _iterate_sampled) and prediction.py's re-discretization along the plan, with the pieces of
 * flatmpc_nl_parts.h. */
#include "flatmpc_nl_parts.h"
/* Built at -O3 under GCC whatever the flags of the library around it (a library with large generated
 * functions is built at -O1 for their compile time): these short loops vectorize there (the element-wise
 * ones, with alias checks), with the same results, GCC reordering no floating-point sum without
 * -ffast-math. */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("O3")
#endif

void flatmpc_nl_step_free(flatmpc_nl_step_t* k) {
  int i;
  if (!k) return;
  if (k->fq) flatmpc_force_qp_free(k->fq);
  for (i = 0; i < k->n_mem; i++) free(k->mem[i]);
  free(k);
}

flatmpc_nl_step_t* flatmpc_nl_step_new(int nx, int nu, int nb, int n_p, int Np, int nc, int nK, int ns,
                                       const int* soft, int L, double lin_tol, double hold_tol, double cost_scale,
                                       double l1, double l2, int opts, int n_hexp, flatmpc_force_qp_t* force) {
  int ok = 1, sa = 5, sr = 6, si = 0, sw = 0, i, NU = Np * nu, nr = Np * nc, m = nr + nK * nu;
  long big = (long)Np * nx * NU;
  flatmpc_nl_step_t* k = calloc(1, sizeof(flatmpc_nl_step_t));
  int n[F_N];
#ifdef FLATMPC_NL_SIZES
  if (nx != FLATMPC_NL_NX || nu != FLATMPC_NL_NU || nb != FLATMPC_NL_NB || Np != FLATMPC_NL_NP ||
      nc != FLATMPC_NL_NC || nK != FLATMPC_NL_NK) { /* not the sizes compiled in */
    free(k);
    k = NULL;
  }
#endif
  if (!k) {
    if (force) flatmpc_force_qp_free(force);
    return NULL;
  }
  k->nx = nx; k->nu = nu; k->nb = nb; k->n_p = n_p; k->Np = Np; k->NU = NU; k->nc = nc; k->nr = nr;
  k->nK = nK; k->m = m; k->ns = ns; k->L = L; k->lin_tol = lin_tol; k->hold_tol = hold_tol; k->cs = cost_scale;
  k->l1 = l1; k->l2 = l2; k->fq = force; k->n_hexp = n_hexp;
  k->has_hold = (opts & 1) != 0; k->sampled = (opts & 2) != 0; k->has_ref = (opts & 4) != 0;
  k->has_law = (opts & 8) != 0; k->preview = (opts & 16) != 0; k->soft_state = (opts & 32) != 0;
  k->every_step = (opts & 64) != 0; k->merit_rho = (opts & 128) != 0;
  n[F_P] = n_p; n[F_DV] = NU; n[F_Q3] = Np * nx * nx; n[F_RBAR] = NU * NU; n[F_A] = nc * nx; n[F_LO] = nr;
  n[F_HI] = nr; n[F_WIDTH] = m; n[F_RSCALE] = m; n[F_UMIN] = nu; n[F_UMAX] = nu; n[F_VMIN] = nu; n[F_VMAX] = nu;
  n[F_KZ] = nu * nx; n[F_AD] = nx * nx; n[F_BD] = nx * nu; n[F_ZEQ] = nx; n[F_PHI] = Np * nx * nx;
  n[F_PSI] = (int)big; n[F_HOLDK] = Np * nu * nx; n[F_X] = nx; n[F_DBAR] = nb; n[F_DPRED] = Np * nb;
  n[F_REFX] = Np * nx; n[F_REFV] = NU; n[F_ZREF] = Np * nx; n[F_PLAN] = NU; n[F_FLAGS] = 2; n[F_U] = nu;
  n[F_SCREEN] = 1; n[F_UOK] = 1; n[F_ULO] = nu; n[F_UHI] = nu; n[F_Z] = nx; n[F_GS] = NU; n[F_HS] = NU * NU;
  n[F_XRES] = NU; n[F_STATUS] = 5; n[F_K] = Np * nu * nx; n[F_JX] = Np * nu * nx; n[F_JD] = Np * nu * nb;
  n[F_DRS] = Np * nx * nb; n[F_S] = nx * nx; n[F_HEXPD] = n_hexp; n[F_HEXPC] = 3; n[F_DHOLD] = nb * nb;
  n[F_PROF] = P_N; n[F_CALLS] = C_N;
  for (i = 0; i < F_N; i++) {
    k->f[i] = nl_alloc(k, n[i], sizeof(double), &ok);
    k->fn[i] = n[i];
  }
  sizes(k, flatmpc_nl_lin_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_ff_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_holdjac_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_acc_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_u_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_hexp_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_accx_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_nl_umap_work, &sa, &sr, &si, &sw);
  sizes(k, flatmpc_rows_alpha_work, &sa, &sr, &si, &sw);
  k->arg = nl_alloc(k, sa, sizeof(double*), &ok);
  k->res = nl_alloc(k, sr, sizeof(double*), &ok);
  k->iw = nl_alloc(k, si, sizeof(int), &ok);
  k->w = nl_alloc(k, sw, sizeof(double), &ok);
  k->soft = nl_alloc(k, ns, sizeof(int), &ok);
  k->hard = nl_alloc(k, m, sizeof(int), &ok);
  k->ym = nl_alloc(k, m, sizeof(double), &ok);
  k->fsc = nl_alloc(k, (long)nK * nu, sizeof(double), &ok);
  k->Jxl = nl_alloc(k, nx * nx, sizeof(double), &ok);
  k->Jdl = nl_alloc(k, nx * nb, sizeof(double), &ok);
  k->lu = nl_alloc(k, nx * nx, sizeof(double), &ok);
  k->Dr = nl_alloc(k, nx * nb, sizeof(double), &ok);
  /* dbar_0 .. dbar_Np in one array: Dst its rows 0 .. Np-1 (the stage starts), D its rows 1 .. Np (x(k+1..k+Np)),
   * and Dst + i nb the pair (dbar_i, dbar_i+1) a plant's sample reads (plan_sample.PlanSample) */
  k->Dst = nl_alloc(k, (long)(Np + 1) * nb, sizeof(double), &ok);
  k->D = k->Dst ? k->Dst + nb : NULL;
  /* the plant's samples' dbar_0 .. dbar_Np: the preview's (Dst), or dbar and dhold dbar (plan_sample.disturbance) */
  k->Dsm = k->preview ? k->Dst : nl_alloc(k, (long)(Np + 1) * nb, sizeof(double), &ok);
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
  k->W3t = nl_alloc(k, big, sizeof(double), &ok);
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
  k->hh = nl_alloc(k, 1, sizeof(double), &ok);
  k->sq = nl_alloc(k, (long)n_hexp * n_hexp, sizeof(double), &ok);
  k->mc = nl_alloc(k, (long)NL_MERITS * (Np * nx + NU + 1), sizeof(double), &ok);
  k->Rref = nl_alloc(k, NU, sizeof(double), &ok);
  if (!ok || !force) {
    flatmpc_nl_step_free(k);
    return NULL;
  }
  if (ns) memcpy(k->soft, soft, sizeof(int) * ns);
  if (k->hard) {
    for (i = 0; i < m; i++) k->hard[i] = 1;
    for (i = 0; i < ns; i++) k->hard[soft[i]] = 0;
  }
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

/* The chain's iterations from Vlin (iterated._iterate_chain, after the feedback's test). */
static void chain_iterations(flatmpc_nl_step_t* k) {
  int it, n, i, r, c, NU = NLS_NU(k), nx = NLS_nx(k);
  const double* Dv = k->f[F_DV];
  k->have_c = 0;
  for (it = 0; it < k->L; it++) {
    int flag;
    if (it) plan_lin(k, k->Vlin);
    if (!nl_finite(k->X, NLS_Np(k) * nx) || !nl_finite(k->S3, NLS_Np(k) * nx * nx)) break;
    for (i = 0; i < NLS_Np(k); i++) /* W3 = S_i Psi_i (stage i's rows reach v_0 .. v_i only) */
      for (r = 0; r < nx; r++) {
        double* w = k->W3 + ((long)i * nx + r) * NU;
        int m = (i + 1) * NLS_nu(k);
        for (n = 0; n < NU; n++) w[n] = 0.0;
        for (c = 0; c < nx; c++) {
          double s = k->S3[(i * nx + r) * nx + c];
          const double* p = k->f[F_PSI] + ((long)i * nx + c) * NU;
          for (n = 0; n < m; n++) w[n] += s * p[n];
        }
      }
    flag = linearized_qp(k, k->X, k->W3, k->Vlin, k->Dst);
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

/* The iterations on the plant's samples from Vlin (iterated._iterate_sampled); have_start: X and W3 hold Vlin's
 * samples and their Jacobian already (samples_from_starts evaluated that start with it). */
static void sampled_iterations_rho(flatmpc_nl_step_t* k, int must_step, int keep_start, int have_start);

/* merit.MERIT_WEIGHT: the hard rows' merit weight in the samples' iterations, in largest multipliers */
#define NL_MERIT_WEIGHT 2.0

/* sampled_iterations_rho with the merit's hard rows weighed by rho from 0 where the options ask for it
 * (MPCDFOptions.merit_multipliers; iterated._iterate_sampled), else by l1, l2 as every other merit (the starts'
 * merits, samples_from_starts) */
static void sampled_iterations(flatmpc_nl_step_t* k, int must_step, int keep_start, int have_start) {
  k->use_rho = k->merit_rho;
  k->rho = 0.0;
  k->n_mc = 0;
  sampled_iterations_rho(k, must_step, keep_start, have_start);
  k->use_rho = 0;
  k->n_mc = 0;
}

static void sampled_iterations_rho(flatmpc_nl_step_t* k, int must_step, int keep_start, int have_start) {
  int it, j, n, NU = NLS_NU(k), nX = NLS_Np(k) * NLS_nx(k), estimated = k->estimated;
  long nW = (long)nX * NU;
  const double* Dv = k->f[F_DV];
  k->have_s = 0;
  k->converged = 0;
  k->estimated = 0;
  if (!have_start) sample(k, k->Vlin, k->X, k->W3);
  if (!(nl_finite(k->X, nX) && nl_finite(k->W3, nW)) && law_plan(k)) {
    memcpy(k->Vlin, k->Vlaw, sizeof(double) * NU);
    sample(k, k->Vlin, k->X, k->W3);
  }
  for (it = 0; it < k->L; it++) {
    int flag, taken = 0, full = 0, small, have_jac = 0, restore;
    double m0, h0;
    if (!(nl_finite(k->X, nX) && nl_finite(k->W3, nW))) break;
    flag = linearized_qp(k, k->X, k->W3, k->Vlin, k->Dsm);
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
    {
      double rho = NL_MERIT_WEIGHT * multiplier_weight(k);
      if (rho > k->rho) {
        k->rho = rho;
        k->n_mc = 0; /* the merits kept were weighed by the old rho */
      }
    }
    m0 = lowered(merit(k, k->X, k->Vlin));
    h0 = stage0_excess(k, k->Vlin);
    restore = h0 > NL_HARD_TOL; /* an infeasible start: a step that halves its input's excess is taken */
    small = settled(k->Vqp, k->Vlin, Dv, NU, k->lin_tol); /* its fractions are the same plan */
    for (j = 0; j < 7; j++) {
      double a = BACKTRACK[j], mt;
      /* the merit needs the samples only; the whole step beyond the tolerance before the last iteration is sampled
       * with its Jacobian: taken, the next iteration's QP needs it (mostly taken: the maglev's first iteration),
       * unless the last step's iterations ended on next_settles (mostly the case again: the Jacobian unused) */
      int jac = a == 1.0 && !small && it < k->L - 1 && !estimated;
      for (n = 0; n < NU; n++) k->Vtry[n] = a != 1.0 ? k->Vlin[n] + a * (k->Vqp[n] - k->Vlin[n]) : k->Vqp[n];
      sample(k, k->Vtry, k->Xt, jac ? k->W3t : NULL);
      mt = nl_finite(k->Xt, nX) ? merit(k, k->Xt, k->Vtry) : INFINITY;
      if (mt < m0 || (restore && mt < INFINITY && stage0_excess(k, k->Vtry) <= 0.5 * h0)) {
        taken = 1;
        full = a == 1.0;
        have_jac = jac;
        memcpy(k->Vnew, k->Vtry, sizeof(double) * NU);
        break;
      }
      if (small) break; /* a QP step within the tolerance that does not lower the merit: converged */
    }
    if (!taken) { /* nothing lowers the start's merit: the first solve keeps the start (iterated._iterate_sampled) */
      if (!k->have_s && (must_step || (keep_start && small))) {
        k->have_s = 1;
        k->flag_s = flag;
        for (n = 0; n < NU; n++) k->Vs[n] = k->Vlin[n] / Dv[n];
      }
      k->converged = small;
      break;
    }
    k->have_s = 1;
    k->flag_s = flag;
    for (n = 0; n < NU; n++) k->Vs[n] = k->Vnew[n] / Dv[n];
    {
      int done = settled(k->Vnew, k->Vlin, Dv, NU, k->lin_tol);
      if (!done && full &&
          next_settles(k->X, k->W3, k->Xt, k->Vlin, k->Vnew, Dv, NLS_Np(k), NLS_nx(k), NU, k->lin_tol)) {
        k->converged = 1; /* the next iteration's step, estimated, is within the tolerance */
        k->estimated = 1;
        break;
      }
      memcpy(k->Vlin, k->Vnew, sizeof(double) * NU);
      k->converged = done || full; /* settled, or a whole QP step that lowered the merit */
      if (done || it == k->L - 1) break; /* no next iteration: the taken plan's samples are not needed */
    }
    /* the taken plan's samples and their Jacobian for the next iteration's QP: those of the trial when it had
     * them (the same values), else computed now */
    if (have_jac) {
      double* t = k->X;
      k->X = k->Xt;
      k->Xt = t;
      t = k->W3;
      k->W3 = k->W3t;
      k->W3t = t;
    } else sample(k, k->Vlin, k->X, k->W3);
  }
}

/* The samples' iterations from the lowest-merit start of the chain's plan (when it solved), the shifted previous
 * plan V0 and the LQR law's, in that order (iterated._sampled_from_starts). The first start evaluated is sampled
 * with its Jacobian into X, W3 (the samples the same values as without it): it is mostly the one taken (the
 * chain's plan on a cold step, V0 on a warm one: 197 of 202 steps on the tanh motor, 149 of 150 on the maglev),
 * whose iterations then start without sampling it again. */
static void samples_from_starts(flatmpc_nl_step_t* k) {
  int n, jj, start = -1, first = -1, NU = NLS_NU(k), nX = NLS_Np(k) * NLS_nx(k);
  double m_start = INFINITY;
  const double* Dv = k->f[F_DV];
  int chain_ok = k->have_c && solved(k->flag_c);
  for (jj = 0; jj < 3; jj++) {
    int j = jj == 0 ? 1 : (jj == 1 ? 0 : 2);
    const double* V = j == 0 ? k->V0 : (j == 1 ? k->Vnew : k->Vlaw);
    double mj;
    if (j == 1) {
      if (!chain_ok) continue;
      for (n = 0; n < NU; n++) k->Vnew[n] = Dv[n] * k->Vc[n];
    }
    if (j == 2 && !law_plan(k)) continue;
    if (first < 0) {
      first = j;
      sample(k, V, k->X, k->W3);
      mj = nl_finite(k->X, nX) ? merit(k, k->X, V) : INFINITY;
    } else {
      sample(k, V, k->Xb, NULL);
      mj = nl_finite(k->Xb, nX) ? merit(k, k->Xb, V) : INFINITY;
    }
    if (start < 0 || mj < lowered(m_start)) {
      start = j;
      m_start = mj;
    }
  }
  if (start == 0) memcpy(k->Vlin, k->V0, sizeof(double) * NU);
  else if (start == 1)
    for (n = 0; n < NU; n++) k->Vlin[n] = Dv[n] * k->Vc[n];
  else memcpy(k->Vlin, k->Vlaw, sizeof(double) * NU);
  phase(k, P_STARTS);
  sampled_iterations(k, start != 1 && !k->warm, k->warm, start == first);
  phase(k, P_SAMPLED);
}

/* The step's result (iterate's return), the plan and u. */
static int output(flatmpc_nl_step_t* k) {
  int n, NU = NLS_NU(k), nu = NLS_nu(k), flag, ok_s = k->sampled && k->have_s && solved(k->flag_s);
  double* status = k->f[F_STATUS];
  const double *Dv = k->f[F_DV], *xr = NULL;
  if (ok_s) {
    flag = k->flag_s;
    xr = k->Vs;
  } else if (k->have_c) {
    flag = k->flag_c;
    xr = k->Vc;
  } else {
    flag = FLATMPC_NL_NONFINITE;
  }
  k->f[F_FLAGS][1] = ok_s && k->converged; /* the next step continues from this plan */
  if (xr) memcpy(k->f[F_XRES], xr, sizeof(double) * NU);
  status[0] = flag;
  status[1] = k->solves;
  status[2] = FLATMPC_NL_DONE;
  if (solved(flag)) {
    double* u = k->f[F_U];
    int ok = 1, a;
    for (n = 0; n < NU; n++) k->f[F_PLAN][n] = Dv[n] * xr[n];
    k->f[F_FLAGS][0] = 1.0;
    cas(k, flatmpc_nl_umap, k->f[F_X], k->f[F_PLAN], PTR(NLS_nb(k) ? k->f[F_DBAR] : NULL),
        PTR(k->n_p ? k->f[F_P] : NULL), u, k->f[F_SCREEN], NULL);
    for (a = 0; a < nu; a++) ok &= (u[a] - u[a] == 0.0) && u[a] >= k->f[F_ULO][a] && u[a] <= k->f[F_UHI][a];
    k->f[F_UOK][0] = ok;
  }
  phase(k, P_OUTPUT);
  k->f[F_PROF][P_TOTAL] = k->t_phase - k->t_begin;
  return FLATMPC_NL_DONE;
}

/* Beyond the generated squarings (hold_expm.HoldExponential._squared): the exponentials again at Ts / 2^j,
 * j = ceil(log2(norm / limit)), each stage's squared j times here, and Ad, Bd read from them unbalanced
 * (hold.hold_from_exponential: Ad = I + Ef[:nz, nz:2nz], Bd = Ef[:nz, 2nz:2nz+nu], Ef = D Eb D^-1). */
static void squared(flatmpc_nl_step_t* k, int j) {
  int i, s, r, c, a, n = k->n_hexp, nx = NLS_nx(k), nu = NLS_nu(k), Np = NLS_Np(k);
  const double* d = k->f[F_HEXPD];
  k->hh[0] = ldexp(k->f[F_HEXPC][0], -j);
  k->arg[2] = k->hh;
  flatmpc_nl_hexp(k->arg, k->res, k->iw, k->w, 0);
  for (i = 0; i < Np; i++) {
    double* E = k->hEb + (long)i * n * n; /* column-major: (r, c) at r + n c */
    for (s = 0; s < j; s++) {
      for (c = 0; c < n; c++)
        for (r = 0; r < n; r++) {
          double t = 0.0;
          for (a = 0; a < n; a++) t += E[r + n * a] * E[a + n * c];
          k->sq[r + n * c] = t;
        }
      memcpy(E, k->sq, sizeof(double) * n * n);
    }
    for (r = 0; r < nx; r++) {
      for (c = 0; c < nx; c++)
        k->hAd[(long)nx * nx * i + r + nx * c] = (r == c ? 1.0 : 0.0) + E[r + n * (nx + c)] * (d[r] / d[nx + c]);
      for (c = 0; c < nu; c++)
        k->hBd[r + nx * (i * nu + c)] = E[r + n * (2 * nx + c)] * (d[r] / d[2 * nx + c]);
    }
  }
}

/* The chain re-discretized along the plan for the moved feedback K (RunningPrediction.stage_feedback with
 * hold_expm.HoldExponential.discretize's generated call, then condensing.varying_prediction): 1 done
 * (fields Phi, Psi), 0 not finite (the last prediction kept). */
static int rediscretize(flatmpc_nl_step_t* k) {
  int i, a, b, r, c, n, nx = NLS_nx(k), nu = NLS_nu(k), nb = NLS_nb(k), Np = NLS_Np(k), NU = NLS_NU(k);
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
  if (k->hnorm[0] - k->hnorm[0] == 0.0 && k->hnorm[0] > hc[2]) {
    squared(k, (int)ceil(log2(k->hnorm[0] / hc[2])));
    k->f[F_STATUS][4] += 1.0;
  }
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

/* A cold step's start (iterated._iterate_chain before its iterations): the chain along Vlin (the LQR law's plan
 * where Vlin has no state in the maps), the feedback along it and its test, the chain re-discretized where the
 * feedback moved. */
static void cold_start(flatmpc_nl_step_t* k) {
  int i, r, c, a, b, nx = NLS_nx(k), nb = NLS_nb(k), nu = NLS_nu(k), Np = NLS_Np(k);
  double *S = k->f[F_S], *prof = k->f[F_PROF];
  chain_base(k);
  plan_lin(k, k->Vlin);
  if (!(nl_finite(k->X, Np * nx) && nl_finite(k->S3, Np * nx * nx)) && law_plan(k)) {
    memcpy(k->Vlin, k->Vlaw, sizeof(double) * NLS_NU(k));
    plan_lin(k, k->Vlin);
  }
  phase(k, P_START);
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
        phase(k, P_FEEDBACK);
        if (rediscretize(k)) { /* accepted: the chain along the plan anew */
          k->f[F_STATUS][3] += 1;
          memcpy(k->f[F_HOLDK], K, sizeof(double) * Np * nu * nx);
          chain_base(k);
          plan_lin(k, k->Vlin);
          phase(k, P_REDISC);
          return;
        }
      }
    }
  }
  phase(k, prof[P_FEEDBACK] > 0.0 ? P_REDISC : P_FEEDBACK); /* after a failed re-discretization: REDISC */
}

int flatmpc_nl_step_begin(flatmpc_nl_step_t* k) {
  int i, r, c, a, b, nx = NLS_nx(k), nb = NLS_nb(k), Np = NLS_Np(k);
  double *S = k->f[F_S], *z = k->f[F_Z], *status = k->f[F_STATUS], *prof = k->f[F_PROF];
  k->t_begin = k->t_phase = nl_now();
  memset(prof, 0, sizeof(double) * P_N);
  memset(k->f[F_CALLS], 0, sizeof(double) * C_N);
  k->solves = 0;
  k->law_state = 0;
  k->n_mc = k->i_mc = 0;
  if (k->has_ref) ref_terms(k);
  k->have_c = k->have_s = 0;
  status[0] = FLATMPC_NL_NONFINITE;
  status[1] = 0;
  status[2] = FLATMPC_NL_DONE;
  status[3] = 0;
  status[4] = 0;
  cas(k, flatmpc_nl_lin, k->f[F_X], PTR(nb ? k->f[F_DBAR] : NULL), PTR(k->n_p ? k->f[F_P] : NULL), NULL, z, k->Jxl,
      PTR(nb ? k->Jdl : NULL));
  inverse(k, k->Jxl, S);
  for (r = 0; r < nx; r++) /* Dr = -S Jd */
    for (c = 0; c < nb; c++) {
      double s = 0.0;
      for (a = 0; a < nx; a++) s += S[r * nx + a] * k->Jdl[a + nx * c];
      k->Dr[r * nb + c] = -s;
    }
  k->warm = k->sampled && !k->every_step && k->f[F_FLAGS][0] != 0.0 && k->f[F_FLAGS][1] != 0.0;
  k->f[F_FLAGS][1] = 0.0;
  if (!nl_finite(z, nx)) {
    phase(k, P_START);
    prof[P_TOTAL] = k->t_phase - k->t_begin;
    return FLATMPC_NL_DONE;
  }
  for (i = 0; i < Np; i++) /* dbar over the horizon, and at the stage starts */
    for (b = 0; b < nb; b++) {
      k->D[i * nb + b] = k->preview ? k->f[F_DPRED][i * nb + b] : k->f[F_DBAR][b];
      k->Dst[i * nb + b] = i ? k->D[(i - 1) * nb + b] : k->f[F_DBAR][b];
    }
  if (k->sampled && !k->preview && nb) {
    const double* T = k->f[F_DHOLD];
    memcpy(k->Dsm, k->f[F_DBAR], sizeof(double) * nb);
    for (b = 0; b < nb; b++) {
      double s = 0.0;
      for (a = 0; a < nb; a++) s += T[b * nb + a] * k->f[F_DBAR][a];
      k->Dsm[nb + b] = s;
    }
    for (i = 2; i <= Np; i++) memcpy(k->Dsm + i * nb, k->Dsm + nb, sizeof(double) * nb);
  }
  if (k->f[F_FLAGS][0]) shifted_plan(k, k->Vlin);
  else if (k->has_ref) memcpy(k->Vlin, k->f[F_REFV], sizeof(double) * NLS_NU(k));
  else memset(k->Vlin, 0, sizeof(double) * NLS_NU(k));
  memcpy(k->V0, k->Vlin, sizeof(double) * NLS_NU(k));
  if (k->warm) { /* the shifted plan of the samples' converged iterations: samples only (iterated.iterate) */
    phase(k, P_START);
    k->have_c = 0;
    samples_from_starts(k);
    if (k->have_s && solved(k->flag_s)) return output(k);
    memcpy(k->Vlin, k->V0, sizeof(double) * NLS_NU(k)); /* it failed: the chain's iterations, as on a cold step */
    k->warm = 0;
  }
  cold_start(k);
  chain_iterations(k);
  phase(k, P_CHAIN);
  if (k->sampled) samples_from_starts(k);
  return output(k);
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif
