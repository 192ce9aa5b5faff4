"""reset(): a reused controller runs bitwise like a freshly constructed one (MPC-DF, NMPC)."""

from __future__ import annotations

import numpy as np
import pytest
from controller_systems import model_file
from faults_model import write_model

from flatmpc import Experiment
from flatmpc.controllers.registry import make_controller
from flatmpc.references import Setpoint


@pytest.mark.parametrize(("system", "controller", "opts"), [
    ("bent_spring", "mpc-df", {}),  # nonlinear state map, operating point p0 = 0.8, v bounds bind
    ("bent_spring", "mpc-df", {"hessian_update_tol": 0.01}),
    ("whirl", "mpc-df", {"reference": Setpoint({"y": 0.6})}),  # input limits bind
    ("whirl", "nmpc-sqp", {"reference": Setpoint({"y": 0.6})}),
])
def test_reset_restores_the_constructed_state(tmp_path, system, controller, opts):
    path = write_model(tmp_path) if system == "bent_spring" else model_file(system, tmp_path)
    exp = Experiment.from_model(path, duration=0.4)

    def make():
        return make_controller(controller, exp.system, exp.maps, exp.scenario, **opts)

    used = make()
    exp.run(used)
    used.reset()
    again = exp.run(used)
    fresh = exp.run(make())
    # Bitwise up to the ~1 ulp run-to-run jitter that two fresh controllers show too (numpy/BLAS
    # kernels depend on the arrays' memory alignment); before the fix the reused one was 1.5e-11 off.
    tol = 1e-14
    np.testing.assert_allclose(again.u, fresh.u, rtol=0, atol=tol * max(1.0, np.max(np.abs(fresh.u))))
    np.testing.assert_allclose(again.x, fresh.x, rtol=0, atol=tol * max(1.0, np.max(np.abs(fresh.x))))
    assert [e.kind for e in again.events] == [e.kind for e in fresh.events]


def test_relinearized_hessian_and_gradient_match_the_einsum_forms(tmp_path):
    """The matmul forms of the nonlinear path give the sum_i W_i' Q_i W_i Hessian and W' Q e gradient."""
    exp = Experiment.from_model(model_file("whirl", tmp_path), duration=0.1)
    c = make_controller("mpc-df", exp.system, exp.maps, exp.scenario, reference=Setpoint({"y": 0.6}), Np=12,
                        linearization="state")  # the one-point linearization (.iterated has its own test)
    x, nb = np.array([0.2, -0.5]), c.n_dbar
    c.step(0.0, x, np.zeros(nb), np.zeros((c.n_preview, nb)))
    S, _ = c._linearize(x, np.zeros(nb), np.zeros(c.nx))
    W3 = np.matmul(S, c.terms.Psi3)
    H = np.einsum("ixn,ixy,iym->nm", W3, c._Q3, W3) + c.Rbar
    np.testing.assert_allclose(c.H, 0.5 * (H + H.T), rtol=1e-12, atol=1e-12 * np.max(np.abs(H)))
    free = np.einsum("xy,iyz,z->ix", S, c.terms.Phi3, c.ws.z)
    W3m, freem = c._prediction(S, c.ws.z)
    np.testing.assert_allclose(freem, free, rtol=1e-13, atol=1e-13)
    e = np.random.default_rng(7).normal(size=free.shape)
    g = np.einsum("ixn,ixy,iy->n", W3, c._Q3, e)
    gm = W3m.reshape(-1, c.NU).T @ np.matmul(c._Q3, e[:, :, None]).reshape(-1)
    np.testing.assert_allclose(gm, g, rtol=1e-12, atol=1e-12 * np.max(np.abs(g)))
