/* flatmpc_clock.h: wall time [s] for the C steps' per-phase profiles (field "prof"), flatmpc, MIT.
 * A monotonic clock, ~20 ns per read (POSIX's clock_gettime). FLATMPC_NO_PROFILE defined, or a build
 * without POSIX's clocks (e.g. -std=c99 without _POSIX_C_SOURCE): no clock, the profile stays 0. */
#ifndef FLATMPC_CLOCK_H
#define FLATMPC_CLOCK_H

#include <time.h>

static double flatmpc_now(void) {
#if defined(FLATMPC_NO_PROFILE) || !defined(CLOCK_MONOTONIC)
  return 0.0;
#else
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
#endif
}

#endif /* FLATMPC_CLOCK_H */
