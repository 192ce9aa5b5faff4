"""MPC-DF's stages alone: FlatOCP (what is asked) and CondensedProblem (what is computed once).

Each stage is built without a controller (nothing compiled, no QP backend) and checked against
the algebra it states; the controller is then checked to run from exactly these stages.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest

from flatmpc import Experiment
from flatmpc.controllers.mpc_df import MPCDFOptions
from flatmpc.controllers.mpc_df.condensing import condensed_prediction
from flatmpc.controllers.mpc_df.ocp import FlatOCP
from flatmpc.controllers.mpc_df.problem import build_problem, condense
from flatmpc.controllers.registry import make_controller
from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.references import Setpoint

NATURAL = Path(__file__).parent / "natural_models"


@pytest.fixture(scope="module")
def bump() -> Experiment:
    return Experiment.from_model("quarter_car", scenario="highway_bump")


@pytest.fixture(scope="module")
def maglev() -> Experiment:
    return Experiment.from_model(str(NATURAL / "maglev.py"))


def _options(exp: Experiment, **kw: object) -> MPCDFOptions:
    return make_controller("mpc-df", exp.system, exp.maps, exp.scenario, engine="python", **kw).options


def test_the_ocp_resolves_names_into_read_only_arrays(bump: Experiment) -> None:
    o = _options(bump)
    ocp = FlatOCP.build(bump.system, bump.maps, o)
    names = bump.system.state_names
    assert ocp.Q.shape == (4, 4) and ocp.Rbar.shape == (o.Np, o.Np)
    for k, w in o.Q.items():
        i = names.index(k)
        assert ocp.Q[i, i] == w
    assert ocp.row_a.shape == (len(o.soft_constraints) + len(o.state_constraints), 4)
    assert ocp.n_soft_rows == len(o.soft_constraints) and ocp.force_limits
    np.testing.assert_array_equal(ocp.u_min, np.asarray(o.u_min, dtype=float).reshape(-1))
    for a in (ocp.Q, ocp.R, ocp.v_min, ocp.row_a, ocp.u_max, ocp.x_lin, ocp.p):
        with pytest.raises(ValueError, match="read-only"):
            a[...] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        ocp.Np = 3  # type: ignore[misc]
    assert "quarter_car" in repr(ocp) and "input limits" in repr(ocp)


@pytest.mark.parametrize(("change", "error", "match"), [
    ({"R": (1.0, 2.0)}, DimensionError, "MPCDFOptions.R"),
    ({"Q": {"nope": 1.0}}, UnknownOptionError, "nope"),
    ({"quantities": {"nope": 1.0}}, UnknownOptionError, "nope"),
    ({"v_min": (-1.0, -1.0, -1.0)}, DimensionError, "v_min"),
])
def test_the_ocp_rejects_what_does_not_fit_the_system(bump: Experiment, change: dict, error: type,
                                                       match: str) -> None:
    o = dataclasses.replace(_options(bump), **change)
    with pytest.raises(error, match=match):
        FlatOCP.build(bump.system, bump.maps, o)


def test_the_ocp_rejects_parameters_of_the_wrong_size(bump: Experiment) -> None:
    with pytest.raises(DimensionError, match="p must have shape"):
        FlatOCP.build(bump.system, bump.maps, _options(bump), p=np.zeros(2))
    with pytest.raises(ConfigurationError, match="MPCDFOptions"):
        FlatOCP.build(bump.system, bump.maps, {"Np": 3})  # type: ignore[arg-type]


def test_the_problem_is_the_condensed_algebra(bump: Experiment) -> None:
    """Built alone, in well under a second: z = M x + N dbar + z0 inverts S, Dr; H = W' Qbar W + Rbar with
    W = blockdiag(S) Psi of the hold's chain; the scaled terms are Dv H Dv / c; arrays read-only."""
    o = _options(bump)
    assert o.quantities  # highway_bump weighs quantities: left out here, so that H is the states' and v's alone
    ocp = FlatOCP.build(bump.system, bump.maps, dataclasses.replace(o, quantities={}))
    t0 = time.perf_counter()
    prob = build_problem(ocp)
    assert time.perf_counter() - t0 < 2.0
    nx, Np, NU = ocp.nx, ocp.Np, ocp.NU
    np.testing.assert_allclose(prob.M @ prob.S, np.eye(nx), atol=1e-10)
    np.testing.assert_allclose(prob.M @ prob.Dr + prob.N, 0.0, atol=1e-10 * max(1.0, np.abs(prob.N).max()))
    Phi, Psi = condensed_prediction(prob.hold.Ad, prob.hold.Bd, Np)
    W = np.kron(np.eye(Np), prob.S) @ Psi
    t = prob.terms
    H = W.T @ prob.Qbar @ W + ocp.Rbar
    np.testing.assert_allclose(t.H, 0.5 * (H + H.T), rtol=1e-12, atol=1e-12 * np.abs(H).max())
    np.testing.assert_allclose(t.Hs, t.Dv[:, None] * t.H * t.Dv[None, :] / t.cost_scale, rtol=1e-14)
    np.testing.assert_allclose(t.F, W.T @ prob.Qbar @ np.kron(np.eye(Np), prob.S) @ Phi,
                               rtol=1e-10, atol=1e-12 * np.abs(t.F).max())
    assert t.H.shape == (NU, NU) and np.all(np.linalg.eigvalsh(t.Hs) > 0)
    with pytest.raises(ValueError, match="read-only"):
        t.H[0, 0] = 1.0
    assert "cond(Hs)" in repr(prob)


def test_re_condensing_the_constructed_hold_gives_the_constructed_terms(bump: Experiment) -> None:
    ocp = FlatOCP.build(bump.system, bump.maps, _options(bump))
    prob = build_problem(ocp)
    again = condense(ocp, prob.hold, prob.S, prob.Dr, prob.Q3, (prob.Dv, prob.cost_scale), prob.residual)
    for f in ("H", "Hs", "F", "Fs", "G", "Gs", "Gds", "g0s", "W"):
        np.testing.assert_array_equal(getattr(again, f), getattr(prob.terms, f), err_msg=f)


def test_the_controller_runs_from_its_stages_and_returns_to_them(bump: Experiment) -> None:
    """The Python step re-condenses along the plan on highway_bump; reset() puts the constructed terms back."""
    c = make_controller("mpc-df", bump.system, bump.maps, bump.scenario, engine="python")
    prob = build_problem(FlatOCP.build(bump.system, bump.maps, c.options))
    np.testing.assert_array_equal(c.problem.terms.Hs, prob.terms.Hs)
    np.testing.assert_array_equal(c.Hs, prob.terms.Hs)
    bump.run(c)
    assert c.n_hold_updates > 0
    assert np.max(np.abs(c.H - prob.terms.H)) > 0.0  # the running prediction moved
    c.reset()
    np.testing.assert_array_equal(c.H, prob.terms.H)
    np.testing.assert_array_equal(c.F, prob.terms.F)


def test_a_state_map_singular_at_the_operating_point_is_the_problem_stages_error(maglev: Experiment) -> None:
    """The maglev's state map needs the air gap x > 0; at the flat origin (no reference) it is singular."""
    o = dataclasses.replace(_options(maglev), reference=None)
    ocp = FlatOCP.build(maglev.system, maglev.maps, o)
    assert np.all(ocp.x_lin == 0.0)
    with pytest.raises(ConfigurationError, match="singular at the flat origin"):
        build_problem(ocp)
    ok = build_problem(FlatOCP.build(maglev.system, maglev.maps,
                                     dataclasses.replace(o, reference=Setpoint({"gap": 0.01}))))
    assert np.all(np.isfinite(ok.S)) and ok.M is None
