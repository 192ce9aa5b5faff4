"""The bundled models: they load by name and by path, carry units, and their scenarios are valid."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from flatmpc.errors import ModelNotFoundError
from flatmpc.flatness import FlatnessMaps
from flatmpc.model_loader import LoadedModel, bundled_models, load_model
from flatmpc.scenario import Scenario
from flatmpc.system import FlatSystem

MODELS = bundled_models()


@pytest.mark.parametrize("name", MODELS)
def test_model_builds_with_units_and_a_valid_scenario(loaded_model: Callable[[str], LoadedModel], name: str) -> None:
    m = loaded_model(name)
    sys_ = m.system
    assert isinstance(sys_, FlatSystem) and sys_.name == name
    assert sys_.description
    for sig in (*sys_.states, *sys_.inputs, *sys_.disturbances):
        assert sig.unit and sig.description, sig.name
    for prm in sys_.parameters:
        assert prm.unit and prm.description and prm.value > 0, prm.name
    scen = m.scenario
    assert isinstance(scen, Scenario)
    assert set(scen.x0) <= set(sys_.state_names)
    assert scen.cost.Q_matrix(sys_.state_names).shape == (sys_.nx, sys_.nx)
    assert scen.cost.R_matrix(sys_.nu).shape == (sys_.nu, sys_.nu)
    vmin, vmax = scen.v_bounds_array(sys_.nu)
    assert np.all(vmin < 0) and np.all(vmax > 0)
    assert scen.Ts * scen.Np < scen.duration
    assert (scen.road is None) == (sys_.nd == 0)


@pytest.mark.parametrize("name", MODELS)
def test_model_loads_by_path_too(repo_root: Path, name: str) -> None:
    m = load_model(repo_root / "models" / f"{name}.py")
    assert m.name == name and m.system.nx == load_model(name).system.nx


def test_unknown_model_lists_the_bundled_ones() -> None:
    with pytest.raises(ModelNotFoundError, match=r"unknown model 'no_such_model'; valid: .*flexible_joint"):
        load_model("no_such_model")


def test_quarter_car_has_table_1_values(loaded_model: Callable[[str], LoadedModel]) -> None:
    sys_ = loaded_model("quarter_car").system
    table1 = {"ms": 216.75, "mu": 28.85, "ks": 21700.0, "cs": 1200.0, "kns": 2170.0, "cns": 120.0, "kt": 184000.0}
    assert dict(zip(sys_.parameter_names, sys_.p_default, strict=True)) == table1


def test_flexible_joint_starts_at_rest_under_gravity(
    loaded_model: Callable[[str], LoadedModel], derived_maps: Callable[[str], FlatnessMaps]
) -> None:
    """x0 is an equilibrium: with v = 0 the input map gives the holding torque MgL sin(q1) and x' = 0."""
    m, maps = loaded_model("flexible_joint"), derived_maps("flexible_joint")
    sys_ = m.system
    x0 = sys_.state_vector(dict(m.scenario.x0))
    p = sys_.p_default
    u_hold = float(maps.input_map(x0, [0.0], [], p))
    MgL = p[sys_.parameter_names.index("MgL")]
    assert u_hold == pytest.approx(MgL * math.sin(x0[0]), rel=1e-12)
    np.testing.assert_allclose(np.array(sys_.f(x0, [u_hold], [], p)).ravel(), 0.0, atol=1e-12)


def test_two_link_arm_gravity_torque_at_rest(
    loaded_model: Callable[[str], LoadedModel], derived_maps: Callable[[str], FlatnessMaps]
) -> None:
    """Holding the stretched horizontal pose takes tau = g(q) of the textbook model."""
    sys_, maps = loaded_model("two_link_arm").system, derived_maps("two_link_arm")
    p = dict(zip(sys_.parameter_names, sys_.p_default, strict=True))
    tau = np.array(maps.input_map(np.zeros(4), [0.0, 0.0], [], sys_.p_default)).ravel()
    g1 = (p["m1"] * p["lc1"] + p["m2"] * p["l1"]) * p["g0"] + p["m2"] * p["lc2"] * p["g0"]
    g2 = p["m2"] * p["lc2"] * p["g0"]
    np.testing.assert_allclose(tau, [g1, g2], rtol=1e-12)


def test_a_model_file_imports_its_sibling_module(tmp_path) -> None:
    """A model file may import a module next to it (shared parameters), as a script run from there can;
    the folder is not left on sys.path."""
    import sys

    from flatmpc.model_loader import load_model

    (tmp_path / "shared_params.py").write_text("MASS = 2.0\n")
    (tmp_path / "sib_model.py").write_text(
        "import casadi as ca\n"
        "from shared_params import MASS\n"
        "from flatmpc import FlatSystem, Parameter, Signal\n"
        "def build():\n"
        "    x, v, u, m = (ca.SX.sym(n) for n in ('x', 'v', 'u', 'm'))\n"
        "    return FlatSystem(name='sib', states=[Signal(x, 'm', 'pos', (-1, 1)), Signal(v, 'm/s', 'vel', (-1, 1))],\n"
        "                      inputs=[Signal(u, 'N', 'force', (-10, 10))], parameters=[Parameter(m, MASS, 'kg')],\n"
        "                      dynamics=[v, u / m], flat_output=[x], output_names=['pos'])\n"
    )
    loaded = load_model(tmp_path / "sib_model.py")
    assert loaded.system.p_default.tolist() == [2.0]
    assert str(tmp_path) not in sys.path
