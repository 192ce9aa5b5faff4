/* flatmpc_config.h: the real type of an exported flatmpc controller.
 * Default double; compile with -DFLATMPC_SINGLE for single precision (float) everywhere:
 * the constant data, the generated CasADi functions and the QP solver. */
#ifndef FLATMPC_CONFIG_H
#define FLATMPC_CONFIG_H

#ifdef FLATMPC_SINGLE
typedef float flatmpc_real;
#define FLATMPC_QP_TOL 1e-5f
#else
typedef double flatmpc_real;
#define FLATMPC_QP_TOL 1e-12
#endif

#endif
