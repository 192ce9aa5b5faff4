"""NMPC-SQP's Hessian (NMPCOptions.hessian): the exact one, Gauss-Newton's, or the first with the second where it
fails ("auto", the default).

Our linear-motor lift stage (tests/natural_models/lift_stage.py: a saturating force constant, tanh friction,
gravity held by a 1 A current) gives the exact Hessian QPs that qrqp cannot solve from the first step on; Gauss-
Newton's (the cost's, positive semidefinite) solves them, and "auto" retries with it: IPOPT's closed loop.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc.compare import compare
from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.nmpc.options import NMPCOptions
from flatmpc.controllers.nmpc.transcription import _gauss_newton
from flatmpc.errors import ConfigurationError, UnknownOptionError

LIFT = Path(__file__).parent / "natural_models" / "lift_stage.py"


def test_the_option_is_checked():
    with pytest.raises(UnknownOptionError, match="gauss-newton"):
        NMPCOptions(Q=1.0, R=1.0, solver="sqp", hessian="newton")
    with pytest.raises(ConfigurationError, match="only applies to solver='sqp'"):
        NMPCOptions(Q=1.0, R=1.0, solver="ipopt", hessian="gauss-newton")
    assert NMPCOptions(Q=1.0, R=1.0, solver="sqp").hessian == "auto"


def test_gauss_newton_is_the_costs_hessian_for_residuals_linear_in_the_decision():
    w, par = ca.SX.sym("w", 3), ca.SX.sym("p", 1)
    M = ca.DM([[2.0, 0.5], [0.5, 1.0]])
    A = np.array([[1.0, -2.0, 0.0], [0.0, 1.0, 3.0]])
    e = ca.mtimes(ca.DM(A), w) - par  # linear: Gauss-Newton's Hessian is the exact one of e' M e
    g = ca.sin(w[0]) * w[2]  # the constraint's curvature is left out
    H = _gauss_newton([(e, M)], w, par, g)
    got = np.array(H(np.r_[0.3, -1.0, 2.0], 0.7, 1.5, 4.0))
    np.testing.assert_allclose(got, 1.5 * 2.0 * A.T @ np.array(M) @ A, rtol=1e-14)
    assert np.all(np.linalg.eigvalsh(got) >= -1e-12)


@pytest.mark.slow  # about 4 s: the exact Hessian's 20 failed cold solves
def test_auto_solves_what_the_exact_hessian_cannot():
    res = compare(str(LIFT), ["nmpc-ipopt", "nmpc-sqp"], duration=0.1)
    exact = compare(str(LIFT), ["nmpc-sqp"], duration=0.1, overrides={"nmpc-sqp": {"hessian": "exact"}})
    runs = {r.name: r for r in res.runs}
    fell = lambda r: int(np.sum(r.result.status == int(StepStatus.FALLBACK)))  # noqa: E731
    assert fell(exact.runs[0]) == exact.runs[0].result.n_steps == 20  # every step: the QPs are indefinite
    assert fell(runs["nmpc-sqp"]) == 0
    assert runs["nmpc-sqp"].cost == pytest.approx(runs["nmpc-ipopt"].cost, rel=1e-4)
