"""QP backends by name.

=====================  =========================================  ===========================
name                   path                                       per solve
=====================  =========================================  ===========================
``"proxsuite"``        ProxSuite dense ProxQP, direct             ``update(g)`` + ``solve()``
``"daqp"``             DAQP ``Model`` workspace, direct           ``update(f)`` + ``solve()``
                       (:data:`DEFAULT_SOLVER`, measured)
``"boxqp"``            flatmpc's own box-QP C solver (the         one C call (ctypes)
                       exported controller's), direct; box QPs
                       only (m = 0), compiled once per machine
``"osqp"``,            qpsolvers (``qpsolvers.solve_problem``)    full setup + solve
``"quadprog"``,
``"piqp"``,
``"clarabel"``,
``"proxqp"``, ...
``"qpsolvers:<b>"``    qpsolvers backend ``<b>`` explicitly,      full setup + solve
                       e.g. ``"qpsolvers:daqp"``
=====================  =========================================  ===========================

A bare name other than ``proxsuite``, ``daqp`` and ``boxqp`` is a qpsolvers backend: ``"proxqp"`` is
ProxQP *through qpsolvers* (set up per call), ``"proxsuite"`` the direct adapter. Any name in
``qpsolvers.available_solvers`` works; a name qpsolvers knows but that is not installed raises
:class:`~flatmpc.errors.SolverUnavailableError` naming the installed ones and the pip command;
any other name raises :class:`~flatmpc.errors.UnknownOptionError`. Before a backend is set up,
:func:`flatmpc.qp.setup_cost.check_qp_setup` refuses a QP whose setup cannot finish (memory,
time cap) and announces a long one with its estimate.
"""

from __future__ import annotations

from flatmpc.errors import SolverUnavailableError, UnknownOptionError
from flatmpc.qp.base import QPSolver
from flatmpc.qp.boxqp_direct import BoxQPSolver
from flatmpc.qp.daqp_direct import DaqpSolver
from flatmpc.qp.problem import QPProblem, QPSettings
from flatmpc.qp.proxsuite_dense import ProxsuiteDenseSolver
from flatmpc.qp.qpsolvers_backend import QpsolversSolver, installed_qpsolvers, known_qpsolvers
from flatmpc.qp.setup_cost import check_qp_setup

__all__ = ["DEFAULT_SOLVER", "DIRECT_SOLVERS", "make_qp_solver", "solver_names", "validate_solver_name"]

DEFAULT_SOLVER = "daqp"
"""The fastest backend that passes the KKT check on every measured case (box-active QPs from the
quarter car's closed loop at Np = 5, 20, 40, 100, 200, ``benchmarks/bench_qp_box.py``; the numbers
are in ``benchmarks/README.md``), and the one for QPs with rows. MPC-DF's ``solver="auto"`` takes
``"boxqp"`` instead for box-only QPs of at most
:data:`flatmpc.controllers.mpc_df.c_engine.BOXQP_MAX_NU` variables, where it is the fastest
passing one (and its step then runs in C)."""

DIRECT_SOLVERS: dict[str, type[QPSolver]] = {
    "proxsuite": ProxsuiteDenseSolver,
    "daqp": DaqpSolver,
    "boxqp": BoxQPSolver,
}
"""Names served by a direct adapter."""

_PREFIX = "qpsolvers:"


def solver_names() -> list[str]:
    """Every valid solver name on this machine (direct ones first, then installed qpsolvers backends)."""
    inst = installed_qpsolvers()
    bare = [b for b in inst if b not in DIRECT_SOLVERS]
    return [*DIRECT_SOLVERS, *bare, *(_PREFIX + b for b in inst)]


def validate_solver_name(name: str) -> tuple[str, str]:
    """``(path, backend)`` for a solver name: ``("direct", "proxsuite")``, ``("qpsolvers", "osqp")``.

    Raises
    ------
    SolverUnavailableError
        A qpsolvers backend that is known but not installed.
    UnknownOptionError
        Any other unknown name (the message lists the valid ones).
    """
    if not isinstance(name, str):
        raise UnknownOptionError("QP solver", repr(name), solver_names())
    if name in DIRECT_SOLVERS:
        return "direct", name
    backend = name[len(_PREFIX) :] if name.startswith(_PREFIX) else name
    if backend in installed_qpsolvers():
        return "qpsolvers", backend
    if backend in known_qpsolvers():
        raise SolverUnavailableError(
            "QP solver",
            name,
            solver_names(),
            hint=(
                f'{backend!r} is a qpsolvers backend that is not installed: run `pip install "qpsolvers[{backend}]"` '
                '(or `pip install "flatmpc[solvers]"` for osqp, quadprog, piqp and clarabel).'
            ),
        )
    raise UnknownOptionError("QP solver", name, solver_names())


def make_qp_solver(name: str, problem: QPProblem, settings: QPSettings | None = None) -> QPSolver:
    """The adapter for solver ``name`` (see the module docstring), set up for ``problem``.

    Parameters
    ----------
    name : str
        ``"daqp"`` (:data:`DEFAULT_SOLVER`), ``"proxsuite"``, ``"boxqp"`` (box QPs only), a
        qpsolvers backend name, or ``"qpsolvers:<backend>"``.
    problem : QPProblem
        The QP; H and the box stay fixed for the adapter's lifetime.
    settings : QPSettings, optional
        Tolerances and warm start (defaults: :class:`QPSettings`).
    """
    path, backend = validate_solver_name(name)
    check_qp_setup(problem.n, problem.m, backend)  # a setup that cannot finish is refused, a long one said
    if path == "direct":
        return DIRECT_SOLVERS[backend](problem, settings)
    return QpsolversSolver(problem, settings, backend=backend)
