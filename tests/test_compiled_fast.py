"""FastFunction buffer and compiled modes, the C build cache and the fallback without a compiler."""

from __future__ import annotations

import gc
import os

import casadi as ca
import numpy as np
import pytest

from flatmpc.compiled import codegen
from flatmpc.compiled.fast import FastFunction
from flatmpc.errors import ConfigurationError, DimensionError, SolverError, UnknownOptionError
from flatmpc.model_loader import load_model
from flatmpc.simulation.integrator import make_rk4

needs_cc = pytest.mark.skipif(codegen.find_compiler()[0] is None, reason="no C compiler")


@pytest.fixture(scope="session")
def session_cache(tmp_path_factory: pytest.TempPathFactory) -> str:
    return str(tmp_path_factory.mktemp("flatmpc_cache"))


@pytest.fixture(autouse=True)
def _isolated(monkeypatch: pytest.MonkeyPatch, session_cache: str) -> None:
    monkeypatch.setenv("FLATMPC_CACHE_DIR", session_cache)
    monkeypatch.delenv("FLATMPC_FAST_MODE", raising=False)


@pytest.fixture(scope="module")
def rk4() -> ca.Function:
    return make_rk4(load_model("quarter_car").system, 0.005, 4)


P_QC = np.array([216.75, 28.85, 21700.0, 1200.0, 2170.0, 120.0, 184000.0])


def mimo() -> ca.Function:
    """Two inputs (a vector and a 3x2 matrix), two outputs (a 2x3 matrix and a vector)."""
    x = ca.SX.sym("x", 3)
    M = ca.SX.sym("M", 3, 2)
    y = ca.SX.sym("y", 2)
    out_m = ca.sin(M.T) * ca.repmat(x.T, 2, 1) + ca.fabs(M.T) ** 1.5
    out_v = ca.vertcat(ca.sumsqr(M @ y), ca.sign(x[0]) * ca.exp(x[1]), ca.fmax(x[2], y[0]), ca.atan2(y[1], x[0]))
    return ca.Function("mimo", [x, M, y], [out_m, out_v], ["x", "M", "y"], ["Mt", "v"])


def fill(ffs: list[FastFunction], vals: dict[str, np.ndarray]) -> None:
    for ff in ffs:
        for name, v in vals.items():
            ff.arg[name][...] = v.reshape(ff.arg[name].shape, order="F")
        ff()


def assert_match(f: ca.Function, ffs: list[FastFunction], vals: dict[str, np.ndarray]) -> None:
    fill(ffs, vals)
    ref = f.call({k: ca.DM(v) for k, v in vals.items()})
    for name in f.name_out():
        r = np.asarray(ca.densify(ref[name]))
        for ff in ffs:
            got = ff.res[name]
            assert got.shape == (r.shape[0],) if r.shape[1] == 1 else got.shape == r.shape
            np.testing.assert_allclose(got, r.reshape(got.shape, order="F"), rtol=1e-12, atol=1e-12)


@needs_cc
def test_rk4_compiled_equals_buffer_equals_casadi(rk4: ca.Function) -> None:
    comp, buf = FastFunction(rk4, mode="compiled"), FastFunction(rk4, mode="buffer")
    assert (comp.mode, buf.mode) == ("compiled", "buffer")
    assert comp.fallback_reason is None and comp.library is not None and comp.library.is_file()
    rng = np.random.default_rng(0)
    for _ in range(25):
        vals = {
            "x": rng.uniform(-0.1, 0.1, 4) * [1, 10, 1, 10],
            "u": rng.uniform(-3000, 3000, 1),
            "d_stages": rng.uniform(-0.1, 0.1, (1, 9)),
            "p": P_QC * rng.uniform(0.8, 1.2, 7),
        }
        assert_match(rk4, [comp, buf], vals)
    # sign(): the relative velocity exactly zero is a branch point of the damper force
    vals = {"x": np.array([0.01, 0.2, 0.0, 0.2]), "u": np.zeros(1), "d_stages": np.zeros((1, 9)), "p": P_QC}
    assert_match(rk4, [comp, buf], vals)


@needs_cc
def test_mimo_matrix_input_and_output() -> None:
    f = mimo()
    comp, buf = FastFunction(f, mode="compiled"), FastFunction(f, mode="buffer")
    assert comp.arg["M"].shape == (3, 2) and comp.arg["M"].flags.f_contiguous
    assert comp.res["Mt"].shape == (2, 3) and comp.res["v"].shape == (4,)
    rng = np.random.default_rng(1)
    for _ in range(25):
        vals = {"x": rng.normal(size=3), "M": rng.normal(size=(3, 2)), "y": rng.normal(size=2)}
        assert_match(f, [comp, buf], vals)


@needs_cc
def test_sparse_inputs_and_outputs_are_bound_densely() -> None:
    x = ca.SX.sym("x", ca.Sparsity.diag(3))
    y = ca.SX.sym("y", 3)
    f = ca.Function("sparse_io", [x, y], [2 * x, ca.diag(y)], ["x", "y"], ["a", "b"])
    comp, buf = FastFunction(f, mode="compiled"), FastFunction(f, mode="buffer")
    for ff in (comp, buf):
        assert ff.arg["x"].shape == (3, 3) and ff.res["b"].shape == (3, 3)
        ff.arg["x"][...] = np.arange(9.0).reshape(3, 3)
        ff.arg["y"][...] = [1.0, 2.0, 3.0]
        ff()
        np.testing.assert_array_equal(ff.res["a"], np.diag([0.0, 8.0, 16.0]))
        np.testing.assert_array_equal(ff.res["b"], np.diag([1.0, 2.0, 3.0]))


@needs_cc
@pytest.mark.parametrize("mode", ["compiled", "buffer"])
def test_in_place_semantics(mode: str) -> None:
    x, A, b = ca.SX.sym("x", 4), ca.SX.sym("A", 4, 4), ca.SX.sym("b", 4)
    f = ca.Function("affine", [x, A, b], [A @ x + b], ["x", "A", "b"], ["y"])
    ff = FastFunction(f, mode=mode)
    y = ff.res["y"]
    ff.arg["A"][...] = np.eye(4)
    ff.arg["x"][:] = [1.0, 2.0, 3.0, 4.0]
    ff()
    np.testing.assert_array_equal(y, [1.0, 2.0, 3.0, 4.0])
    ff.arg["b"][2] = 10.0  # a single element written after construction and a first call
    ff.arg["A"][0, 1] = 1.0
    ff()
    assert ff.res["y"] is y
    np.testing.assert_array_equal(y, [3.0, 2.0, 13.0, 4.0])


@needs_cc
def test_cache_is_reused_and_keyed_by_settings(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path))
    system = load_model("quarter_car").system
    f = make_rk4(system, 0.005, 4)
    n0 = codegen.stats["compiled"]
    first = FastFunction(f)
    assert first.mode == "compiled" and codegen.stats["compiled"] == n0 + 1
    assert first.library.parent == tmp_path / "compiled"
    mtime = os.stat(first.library).st_mtime_ns
    second = FastFunction(make_rk4(system, 0.005, 4))  # rebuilt Function, same settings
    assert second.library == first.library and codegen.stats["compiled"] == n0 + 1
    assert os.stat(first.library).st_mtime_ns == mtime
    other = FastFunction(make_rk4(system, 0.01, 4))  # other settings: another library
    assert other.library != first.library and codegen.stats["compiled"] == n0 + 2
    assert sorted(p.suffix for p in (tmp_path / "compiled").iterdir()) == [".c", ".c", ".json", ".json", ".so", ".so"]


def test_cache_dir_resolution(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "a"))
    assert codegen.cache_dir() == tmp_path / "a"
    monkeypatch.delenv("FLATMPC_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert codegen.cache_dir() == tmp_path / "xdg" / "flatmpc"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert codegen.cache_dir() == tmp_path / "home" / ".cache" / "flatmpc"


@pytest.mark.parametrize("env", [{"CC": "/nonexistent"}, {"PATH": "EMPTY"}])
def test_fallback_without_compiler(rk4: ca.Function, monkeypatch: pytest.MonkeyPatch, tmp_path, env) -> None:
    if "CC" in env:
        monkeypatch.setenv("CC", env["CC"])
    else:
        monkeypatch.delenv("CC", raising=False)
        (tmp_path / "bin").mkdir()
        monkeypatch.setenv("PATH", str(tmp_path / "bin"))
    ff = FastFunction(rk4)  # auto
    assert ff.mode == "buffer" and ff.library is None
    assert ff.fallback_reason and ("CC" in ff.fallback_reason or "no C compiler" in ff.fallback_reason)
    ff.arg["p"][:] = P_QC
    ff.arg["x"][:] = [0.01, 0.0, 0.0, 0.0]
    ff()
    assert np.all(np.isfinite(ff.res["x_next"])) and ff.res["x_next"][0] != 0.0
    with pytest.raises(ConfigurationError, match=r"install gcc.*mode='buffer'"):
        FastFunction(rk4, mode="compiled")
    assert FastFunction(rk4, mode="buffer").fallback_reason is None


def test_env_mode_overrides_auto_only(rk4: ca.Function, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLATMPC_FAST_MODE", "buffer")
    assert FastFunction(rk4).mode == "buffer"
    if codegen.find_compiler()[0] is not None:
        assert FastFunction(rk4, mode="compiled").mode == "compiled"
    monkeypatch.setenv("FLATMPC_FAST_MODE", "fastest")
    with pytest.raises(UnknownOptionError, match="FLATMPC_FAST_MODE"):
        FastFunction(rk4)
    monkeypatch.setenv("FLATMPC_FAST_MODE", "compiled")
    monkeypatch.setenv("CC", "/nonexistent")
    with pytest.raises(ConfigurationError):
        FastFunction(rk4)
    with pytest.raises(UnknownOptionError):
        FastFunction(rk4, mode="fast")  # type: ignore[arg-type]


@needs_cc
def test_uncompilable_function_falls_back(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(codegen, "generate_source", lambda f: "#error not C\n")
    f = mimo()
    ff = FastFunction(f)
    assert ff.mode == "buffer" and "failed" in ff.fallback_reason
    with pytest.raises(ConfigurationError, match="mimo"):
        FastFunction(f, mode="compiled")


@needs_cc
def test_nonzero_return_code_raises_solver_error(monkeypatch: pytest.MonkeyPatch) -> None:
    real = codegen.generate_source

    def failing(f: ca.Function) -> str:
        src = real(f)
        call = "return casadi_f0(arg, res, iw, w, mem);"
        assert src.count(call) == 1
        return src.replace(call, "casadi_f0(arg, res, iw, w, mem); return arg[0][0] > 0 ? 3 : 0;")

    monkeypatch.setattr(codegen, "generate_source", failing)
    x = ca.SX.sym("x", 2)
    ff = FastFunction(ca.Function("fails_if_positive", [x], [2 * x], ["x"], ["y"]), mode="compiled")
    ff.arg["x"][:] = [-1.0, 1.0]
    ff()
    np.testing.assert_array_equal(ff.res["y"], [-2.0, 2.0])
    ff.arg["x"][0] = 1.0
    with pytest.raises(SolverError, match=r"fails_if_positive.*error code 3"):
        ff()
    ff.arg["x"][0] = -1.0
    ff()  # usable again afterwards


@needs_cc
def test_more_instances_than_slots(rk4: ca.Function) -> None:
    rng = np.random.default_rng(2)
    ffs = [FastFunction(rk4, mode="compiled") for _ in range(codegen.N_SLOTS + 3)]
    assert len({ff.library for ff in ffs}) == 1
    inputs = []
    for ff in ffs:  # distinct inputs written first, then every instance evaluated
        vals = {"x": rng.uniform(-0.05, 0.05, 4), "u": rng.uniform(-1e3, 1e3, 1), "d_stages": np.zeros((1, 9))}
        vals["p"] = P_QC
        for name, v in vals.items():
            ff.arg[name][...] = v.reshape(ff.arg[name].shape)
        inputs.append(vals)
    for ff in ffs:
        ff()
    for ff, vals in zip(ffs, inputs, strict=True):  # no slot cross-wiring: each result is from its own inputs
        ref = np.asarray(rk4.call({k: ca.DM(v) for k, v in vals.items()})["x_next"]).ravel()
        np.testing.assert_allclose(ff.res["x_next"], ref, rtol=1e-12, atol=1e-12)
    lib = codegen._LIBS[str(ffs[0].library)]
    del ff, ffs
    gc.collect()
    assert len(lib.free) == codegen.N_SLOTS  # slots are returned when an evaluator dies


@needs_cc
def test_bind_compiled_checks_buffers() -> None:
    f = mimo()
    good = [np.zeros(3), np.zeros((3, 2), order="F"), np.zeros(2)]
    with pytest.raises(DimensionError, match="'M'"):
        codegen.bind_compiled(f, [good[0], np.zeros((3, 2)), good[2]], [np.zeros((2, 3), order="F"), np.zeros(4)], True)
    with pytest.raises(DimensionError, match="3 inputs"):
        codegen.bind_compiled(f, good[:2], [np.zeros((2, 3), order="F"), np.zeros(4)], True)
    ev = codegen.bind_compiled(f, good, [np.zeros((2, 3), order="F"), np.zeros(4)], True)
    assert callable(ev) and ev.library.is_file()


def test_repr_and_not_picklable(rk4: ca.Function) -> None:
    import pickle

    ff = FastFunction(rk4, mode="buffer")
    assert repr(ff) == "FastFunction('quarter_car_plant_step', mode='buffer')"
    with pytest.raises(TypeError, match="pickled"):
        pickle.dumps(ff)


@needs_cc
def test_a_lazy_function_compiles_on_prepare_only(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Nothing is compiled at construction; ``prepare`` compiles (in the background inside concurrent_builds); a
    call before any ``prepare`` evaluates in buffer mode for good. Either way it evaluates as the eager one."""
    from flatmpc.compiled.deferred import concurrent_builds

    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path))
    x = np.array([0.3, -1.2, 2.0])
    M = np.arange(6.0).reshape(3, 2) - 2.5
    y = np.array([0.7, -0.4])
    eager = FastFunction(mimo(), mode="compiled")
    fill([eager], {"x": x, "M": M, "y": y})
    eager()
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "empty"))
    before = codegen.stats["compiled"]
    called, prepared = FastFunction(mimo(), lazy=True), FastFunction(mimo(), lazy=True)
    assert codegen.stats["compiled"] == before and not (tmp_path / "empty").exists()
    with concurrent_builds():
        prepared.prepare()
        prepared.prepare()  # a second prepare does nothing
    assert prepared._pending is None and prepared.mode == "compiled"
    assert codegen.stats["compiled"] == before + 1  # built once, into the empty cache
    fill([called, prepared], {"x": x, "M": M, "y": y})  # called before any prepare: buffer mode
    called.prepare()  # too late: it stays in buffer mode
    assert called.mode == "buffer" and "prepare()" in called.fallback_reason
    assert codegen.stats["compiled"] == before + 1
    np.testing.assert_array_equal(prepared.res["Mt"], eager.res["Mt"])
    np.testing.assert_array_equal(prepared.res["v"], eager.res["v"])
    np.testing.assert_allclose(called.res["Mt"], eager.res["Mt"], rtol=1e-14, atol=0)
    np.testing.assert_allclose(called.res["v"], eager.res["v"], rtol=1e-14, atol=0)


def test_a_lazy_function_in_buffer_mode_is_built_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """``lazy`` defers a compile only: in buffer mode there is none, the function is bound at construction."""
    monkeypatch.setenv("FLATMPC_FAST_MODE", "buffer")
    ff = FastFunction(mimo(), lazy=True)
    assert ff._pending is None and ff.mode == "buffer"
    ff.prepare()
    fill([ff], {"x": np.ones(3), "M": np.ones((3, 2)), "y": np.ones(2)})
    ff()
    assert np.all(np.isfinite(ff.res["v"]))
