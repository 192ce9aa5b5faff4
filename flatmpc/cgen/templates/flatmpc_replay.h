/* flatmpc_replay.h: reader of replay.bin (written by flatmpc export) for the test and bench.
 *
 * File: little-endian float64. Header of 8 values: magic 7466.0, version (1, 2 with plans, 3 with plans
 * and references), n_steps, nx, n_dbar, n_preview_values (Np * n_dbar or 0), nu, n_plan (version 1: 0);
 * version 3 adds n_ref. Then per step: x[nx], dbar[n_dbar], preview[n_preview_values], u[nu] (Python's),
 * v[nu] (Python's), status (Python's), plan[n_plan] (Python's whole plan, versions 2 and 3), ref[n_ref]
 * (version 3: the step's reference [z_ref (Np nx); v_ref (Np nu)]).
 * Test/bench code only (uses stdio and malloc); the controller library does not include it.
 */
#ifndef FLATMPC_REPLAY_H
#define FLATMPC_REPLAY_H

#include <stdio.h>
#include <stdlib.h>

typedef struct {
  long n_steps, nx, nb, npre, nu, nplan, nref, stride;
  double* data;
} flatmpc_replay;

/* "step k" of a test's largest difference, or "equal at every step" where every step agreed exactly (k < 0);
 * buf (n chars) holds the text of the first. */
static inline const char* flatmpc_replay_at_step(long k, char* buf, size_t n) {
  if (k < 0) return "equal at every step";
  snprintf(buf, n, "step %ld", k);
  return buf;
}

static int flatmpc_replay_load(const char* path, flatmpc_replay* r) {
  double h[9];
  size_t n;
  FILE* f = fopen(path, "rb");
  if (!f) { fprintf(stderr, "cannot open %s\n", path); return 1; }
  if (fread(h, sizeof(double), 8, f) != 8 || h[0] != 7466.0 || (h[1] != 1.0 && h[1] != 2.0 && h[1] != 3.0) ||
      (h[1] == 3.0 && fread(h + 8, sizeof(double), 1, f) != 1)) {
    fprintf(stderr, "%s is not a flatmpc replay file (version 1, 2 or 3)\n", path);
    fclose(f);
    return 1;
  }
  r->n_steps = (long)h[2]; r->nx = (long)h[3]; r->nb = (long)h[4]; r->npre = (long)h[5]; r->nu = (long)h[6];
  r->nplan = h[1] >= 2.0 ? (long)h[7] : 0;
  r->nref = h[1] == 3.0 ? (long)h[8] : 0;
  r->stride = r->nx + r->nb + r->npre + 2 * r->nu + 1 + r->nplan + r->nref;
  n = (size_t)(r->n_steps * r->stride);
  r->data = (double*)malloc(n * sizeof(double) + 1);
  if (!r->data || fread(r->data, sizeof(double), n, f) != n) {
    fprintf(stderr, "%s: truncated\n", path);
    fclose(f);
    return 1;
  }
  fclose(f);
  return 0;
}

#endif
