"""flatmpc export without a C compiler: extraction, the mirrored step function, sources, CLI, replay files."""

from __future__ import annotations

import re

import casadi as ca
import numpy as np
import pytest
from test_export_c import OWN_MODEL

import flatmpc
from flatmpc.cli import main
from flatmpc.controllers.mpc_df import StateConstraint
from flatmpc.errors import ConfigurationError, DimensionError
from flatmpc.export import Recording, extract, read_replay, write_replay
from flatmpc.export.cgen import write_sources
from flatmpc.export.extract import _runs, _toeplitz_blocks, general_step_function


@pytest.fixture(scope="module")
def own_experiment(tmp_path_factory: pytest.TempPathFactory) -> flatmpc.Experiment:
    p = tmp_path_factory.mktemp("model") / "quadratic_chain.py"
    p.write_text(OWN_MODEL)
    return flatmpc.Experiment.from_model(p)


@pytest.fixture(scope="module")
def fj_experiment() -> flatmpc.Experiment:
    return flatmpc.Experiment.from_model("flexible_joint", duration=0.2)


def _python_terms(ctrl, x, dbar, preview):
    """z, gs, Hs as the controller's own general path computes them (numpy)."""
    z = np.zeros(ctrl.nx)
    S, Dr = ctrl._linearize(x, dbar, z)
    if ctrl.preview_model:
        ctrl.ws.dpred[:] = preview.reshape(-1)
    gs = np.zeros(ctrl.NU)
    ctrl.hess.S_H[:] = np.nan_to_num(ctrl.hess.S_H) + 1.0  # force the Hessian rebuild
    Hs = ctrl._relinearized_terms(S, Dr, x, dbar, z, gs)
    return z, S, gs, Hs


@pytest.mark.parametrize("structured", [True, False])
@pytest.mark.parametrize("which", ["flexible_joint", "own"])
def test_general_step_function_mirrors_the_controller(which, structured, own_experiment, fj_experiment):
    exp = own_experiment if which == "own" else fj_experiment
    name = "mpc-df-preview" if which == "own" else "mpc-df"
    ctrl = exp.make_controller(name, solver="daqp")
    sf = general_step_function(ctrl, structured=structured)
    f = sf.function
    rng = np.random.default_rng(7)
    lo = np.array([s.range[0] for s in exp.system.states])
    hi = np.array([s.range[1] for s in exp.system.states])
    for _ in range(5):
        x = rng.uniform(lo, hi) * 0.5
        dbar = rng.uniform(-0.1, 0.1, ctrl.n_dbar)
        preview = rng.uniform(-0.1, 0.1, (ctrl.Np, ctrl.n_dbar))
        args = {"x": x, "dbar": dbar, **sf.constants}
        if "preview" in f.name_in():
            args["preview"] = preview.reshape(-1)
        for k in list(args):
            sp = f.sparsity_in(f.index_in(k))
            args[k] = ca.DM(sp, np.asarray(args[k], dtype=float).reshape(-1, order="F"))
        out = {k: np.array(v, dtype=float) for k, v in f.call(args).items()}
        z, S, gs, Hs = _python_terms(ctrl, x, dbar, preview)
        np.testing.assert_allclose(out["z"].reshape(-1), z, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(out["S"], S, rtol=1e-12, atol=1e-12 * np.abs(S).max())
        np.testing.assert_allclose(out["gs"].reshape(-1), gs, rtol=1e-11, atol=1e-11 * np.abs(gs).max())
        np.testing.assert_allclose(out["Hs"], Hs, rtol=1e-11, atol=1e-11 * np.abs(Hs).max())
        assert np.array_equal(out["Hs"], out["Hs"].T) or not structured


def test_structure_detection(fj_experiment):
    ctrl = fj_experiment.make_controller("mpc-df", terminal_cost="dare")
    a = _toeplitz_blocks(np.asarray(ctrl.terms.Psi3), ctrl.nu)
    assert a is not None and len(a) == ctrl.Np
    np.testing.assert_array_equal(a[0], ctrl.Bd)
    bad = np.array(ctrl.terms.Psi3)
    bad[3, 0, 1] *= 1.5
    assert _toeplitz_blocks(bad, ctrl.nu) is None
    assert _runs(np.asarray(ctrl._Q3)) == [(0, ctrl.Np - 2), (ctrl.Np - 1, ctrl.Np - 1)]  # DARE terminal weight


def test_extract_rejects_rows_and_other_controllers(fj_experiment):
    sc = StateConstraint({"q1": 1.0, "q2": -1.0}, -0.1, 0.1, name="twist")
    with pytest.raises(ConfigurationError, match="box-constrained QP only"):
        extract(fj_experiment.make_controller("mpc-df", state_constraints=(sc,)))
    with pytest.raises(ConfigurationError, match="box-constrained QP only"):
        extract(fj_experiment.make_controller("mpc-df", u_min=-1.0, u_max=1.0))
    with pytest.raises(ConfigurationError, match="expected an MPC-DF controller"):
        extract(fj_experiment.make_controller("dfff"))


def test_sources_hold_the_controller_data(tmp_path):
    exp = flatmpc.Experiment.from_model("quarter_car", duration=0.1)
    ctrl = exp.make_controller("mpc-df", v_min=-1e-3, v_max=1e-3)
    data = extract(ctrl)
    files = write_sources(data, tmp_path)
    h = files["header"].read_text()
    for k, v in (("NX", 4), ("NU", 1), ("NDBAR", 3), ("NP", 5), ("NV", 5), ("NPREVIEW", 0), ("LINEAR", 1)):
        assert f"#define MPCDF_QUARTER_CAR_{k} {v}\n" in h
    c_src = files["controller"].read_text()
    K = -np.linalg.inv(ctrl.Hs)
    assert repr(float(K[0, 0])) in c_src and repr(float(ctrl._lbs[0])) in c_src
    assert "mpcdf_quarter_car_cas_step(" in files["casadi"].read_text()
    assert re.findall(r"#include\s*<([^>]+)>", c_src) == ["math.h"]
    assert "malloc" not in c_src + files["qp"].read_text() + files["casadi"].read_text()


def test_replay_file_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    rec = Recording(rng.normal(size=(7, 4)), rng.normal(size=(7, 3)), np.zeros((7, 0)), rng.normal(size=(7, 1)),
                    rng.normal(size=(7, 1)), np.array([0, 0, 2, 0, 0, 0, 0], dtype=float))
    p = write_replay(tmp_path / "r.bin", rec)
    back = read_replay(p)
    for k in ("x", "dbar", "preview", "u", "v", "status"):
        np.testing.assert_array_equal(getattr(back, k), getattr(rec, k))
    p.write_bytes(p.read_bytes()[:-8])
    with pytest.raises(DimensionError, match="truncated"):
        read_replay(p)
    (tmp_path / "x.bin").write_bytes(b"\0" * 64)
    with pytest.raises(ConfigurationError, match="not a flatmpc replay file"):
        read_replay(tmp_path / "x.bin")


def test_cli_export(tmp_path, capsys):
    out = tmp_path / "qc"
    assert main(["export", "quarter_car", "--out", str(out), "--no-replay", "--set", "v_max=0.001",
                 "--set", "v_min=-0.001"]) == 0
    assert (out / "mpcdf_quarter_car.h").is_file() and (out / "Makefile").is_file()
    assert not (out / "replay.bin").exists()
    text = capsys.readouterr().out
    assert "make -C" in text and "make test and make bench need an export without --no-replay" in text
    assert " test, timing:" not in text  # no test to advertise without its replay
    assert main(["export", "quarter_car", "--out", str(out), "--controller", "lqr", "--no-replay"]) == 2
    assert main(["export", "quarter_car", "--out", str(out), "--scenario", "no_such", "--no-replay"]) == 2
    assert main(["export", "quarter_car", "--out", str(out), "--no-replay", "--set", "bogus=1"]) == 2
    with pytest.raises(SystemExit) as e:
        main(["export", "quarter_car", "--out", str(out), "--set", "v_max"])
    assert e.value.code == 2
