"""QP backends behind one adapter interface (build the QP, then solve it).

``QPProblem`` holds the data, ``make_qp_solver(name, problem, settings)`` sets a backend up
once, ``solver.solve(g, ...) -> QPResult`` solves with new per-step data, and
``kkt_residuals(problem, result)`` checks a solution. Backend names and paths:
:mod:`flatmpc.qp.factory`.

Choosing the backend (measured)
-------------------------------
The default must be the fastest backend that passes the KKT check on every bench case. Measured
on box-active QPs recorded from the quarter car's real closed-loop steps (v limits scaled until
the box is active on >= 50 % of the 2800 steps: 70 % at Np = 5 and 20, 93 % at Np = 100 and
95 % at Np = 200, where the scenario's own +-3000 already binds), every backend solving the same
sequence interleaved and every solution KKT-checked (relative residuals <= 1e-6):
``benchmarks/bench_qp_box.py``, numbers in ``benchmarks/results/bench_qp_box.txt`` and
``benchmarks/README.md``. **DAQP direct is the fastest backend that passes every case**:
median per solve 93 / 67 / 221 / 945 us at Np = 5 / 20 / 100 / 200 against ProxSuite direct's
240 / 246 / 2065 / 10381 us (interleaved, on the loaded shared 2-core machine: ratios, not
absolute times, carry over), and ProxSuite fails the KKT check on 3 of the 2800 Np = 200 QPs it
reports SOLVED. In the closed loop (``flatmpc bench``, row ``mpc-df@box=binding``, box active
on 70 % of the steps) DAQP's whole step is 35.7 us median against ProxSuite's 101 us, same run. The
qpsolvers path sets each backend up per call (0.2-0.5 ms for DAQP, PIQP, ProxQP, quadprog;
5-20 ms for OSQP and Clarabel). The default backend of MPC-DF is its ``solver`` option
(:class:`flatmpc.controllers.mpc_df.MPCDFOptions`); :data:`flatmpc.qp.factory.DEFAULT_SOLVER`
names the measured choice. ProxSuite direct stays a first-class backend: it is set up once,
updates only the changed vectors, warm-starts, and retries cold when a warm start stalls
(:mod:`flatmpc.qp.proxsuite_dense`): no unsolved QP and no closed-loop fallback at Np = 100
and 200 on those sequences.

``"boxqp"`` (:mod:`flatmpc.qp.boxqp_direct`) is flatmpc's own dense primal active-set box-QP
solver, the C that ``flatmpc export`` ships, compiled once per machine into the compile cache and
called through ctypes; box QPs only (rows raise ConfigurationError: use ``"daqp"``). It needs a C
compiler (else SolverUnavailableError). Its numbers are in ``benchmarks/bench_qp_box.py``'s
output; whether it becomes the default is decided from that measurement.
"""

from flatmpc.qp.base import QPSolver
from flatmpc.qp.boxqp_direct import BoxQPSolver
from flatmpc.qp.daqp_direct import DaqpSolver
from flatmpc.qp.factory import DIRECT_SOLVERS, make_qp_solver, solver_names, validate_solver_name
from flatmpc.qp.kkt import KKTResiduals, kkt_residuals
from flatmpc.qp.problem import QPProblem, QPResult, QPSettings, QPStatus
from flatmpc.qp.proxsuite_dense import ProxsuiteDenseSolver
from flatmpc.qp.qpsolvers_backend import QpsolversSolver, installed_qpsolvers, known_qpsolvers

__all__ = [
    "DIRECT_SOLVERS",
    "BoxQPSolver",
    "DaqpSolver",
    "KKTResiduals",
    "ProxsuiteDenseSolver",
    "QPProblem",
    "QPResult",
    "QPSettings",
    "QPSolver",
    "QPStatus",
    "QpsolversSolver",
    "installed_qpsolvers",
    "kkt_residuals",
    "known_qpsolvers",
    "make_qp_solver",
    "solver_names",
    "validate_solver_name",
]
