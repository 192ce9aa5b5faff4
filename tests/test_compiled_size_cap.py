"""The cap on the generated C size (FLATMPC_MAX_C_MB): fallback, error, validation, estimate."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flatmpc.compiled import codegen, size_cap
from flatmpc.compiled.fast import FastFunction
from flatmpc.errors import ConfigurationError
from flatmpc.model_loader import load_model
from flatmpc.simulation.integrator import make_rk4

needs_cc = pytest.mark.skipif(codegen.find_compiler()[0] is None, reason="no C compiler")


@pytest.fixture(autouse=True)
def _fresh_cache(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("FLATMPC_FAST_MODE", raising=False)
    monkeypatch.delenv(size_cap.ENV_MAX_C_MB, raising=False)


def small() -> ca.Function:
    """``y = sin(x) * a + x**2`` on 3-vectors: a few dozen SX instructions, ~7 kB of C."""
    x, a = ca.SX.sym("x", 3), ca.SX.sym("a")
    return ca.Function("small_cap_fn", [x, a], [ca.sin(x) * a + x**2], ["x", "a"], ["y"])


def chain(n: int) -> ca.Function:
    """``n`` additions in a row: ``n + 2`` SX instructions."""
    y = ca.SX.sym("y")
    e = y
    for _ in range(n):
        e = e + y
    return ca.Function(f"chain_{n}", [y], [e], ["y"], ["z"])


def built_files(tmp_path) -> list:
    root = tmp_path / "cache" / "compiled"
    return sorted(p.name for p in root.glob("*")) if root.exists() else []


@needs_cc
def test_normal_case_is_compiled(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = small()
    ff = FastFunction(f)
    assert ff.mode == "compiled" and ff.fallback_reason is None
    monkeypatch.setenv(size_cap.ENV_MAX_C_MB, "0.5")  # 500 kB: far above this source
    assert FastFunction(f, mode="compiled").mode == "compiled"
    assert len(codegen.generate_source(f).encode()) < size_cap.DEFAULT_MAX_C_MB * 1e6


@needs_cc
def test_tiny_cap_falls_back_to_buffer_in_auto_mode(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(size_cap.ENV_MAX_C_MB, "0.001")  # 1000 bytes, below any generated source
    ff = FastFunction(small())
    assert ff.mode == "buffer" and ff.library is None
    reason = ff.fallback_reason
    assert reason is not None
    for part in ("small_cap_fn", "0.001 MB", "FLATMPC_MAX_C_MB", "mode='buffer'", "not compiled"):
        assert part in reason, (part, reason)
    size_mb = len(codegen.generate_source(small()).encode()) / 1e6
    assert f"{size_mb:.3g} MB" in reason
    assert not any(n.endswith(".so") for n in built_files(tmp_path)), "a capped source was compiled"
    ff.arg["x"][:] = [0.1, -0.2, 0.3]
    ff.arg["a"][:] = 2.0
    ff()
    x = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(ff.res["y"], np.sin(x) * 2.0 + x**2, rtol=1e-14)


@needs_cc
def test_tiny_cap_is_an_error_in_compiled_mode(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(size_cap.ENV_MAX_C_MB, "0.001")
    with pytest.raises(ConfigurationError, match=r"small_cap_fn.*0\.001 MB.*FLATMPC_MAX_C_MB.*mode='buffer'"):
        FastFunction(small(), mode="compiled")
    monkeypatch.setenv("FLATMPC_FAST_MODE", "compiled")
    with pytest.raises(ConfigurationError, match="size cap"):
        FastFunction(small())


@needs_cc
def test_cap_applies_to_a_cached_build_too(monkeypatch: pytest.MonkeyPatch) -> None:
    f = small()
    assert FastFunction(f).mode == "compiled"  # now cached
    monkeypatch.setenv(size_cap.ENV_MAX_C_MB, "0.001")
    ff = FastFunction(f)
    assert ff.mode == "buffer" and "FLATMPC_MAX_C_MB" in (ff.fallback_reason or "")


@pytest.mark.parametrize("value", ["0", "-3", "abc", "nan", "inf", "1e-400"])
def test_bad_cap_values_are_rejected(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    monkeypatch.setenv(size_cap.ENV_MAX_C_MB, value)
    with pytest.raises(ConfigurationError, match=rf"FLATMPC_MAX_C_MB.*{value!r}"):
        size_cap.max_c_bytes()
    if codegen.find_compiler()[0] is not None:
        with pytest.raises(ConfigurationError, match="FLATMPC_MAX_C_MB"):
            FastFunction(small())  # auto mode does not hide a malformed setting
    assert FastFunction(small(), mode="buffer").mode == "buffer"  # never read in buffer mode


def test_cap_values(monkeypatch: pytest.MonkeyPatch) -> None:
    assert size_cap.max_c_bytes() == int(size_cap.DEFAULT_MAX_C_MB * 1e6)
    monkeypatch.setenv(size_cap.ENV_MAX_C_MB, " 2.5 ")
    assert size_cap.max_c_bytes() == 2_500_000


@needs_cc
def test_estimate_refuses_before_generating(monkeypatch: pytest.MonkeyPatch) -> None:
    f = chain(5000)  # 5002 instructions: at least 40 kB of C
    monkeypatch.setenv(size_cap.ENV_MAX_C_MB, "0.02")
    calls = []
    monkeypatch.setattr(codegen, "generate_source", lambda g: calls.append(g) or "")
    ff = FastFunction(f)
    assert ff.mode == "buffer" and not calls, "the source was generated although the estimate exceeds the cap"
    assert "would be at least 0.04 MB" in (ff.fallback_reason or "") and "5002 SX instructions" in ff.fallback_reason
    ff.arg["y"][:] = 1.5
    ff()
    assert ff.res["z"][0] == pytest.approx(1.5 * 5001)


def quarter_car_rk4() -> ca.Function:
    return make_rk4(load_model("quarter_car").system, 0.005, 4)


@pytest.mark.parametrize("make", [small, lambda: chain(3000), quarter_car_rk4])
def test_estimate_is_a_lower_bound(make) -> None:
    f = make()
    n_bytes = len(codegen.generate_source(f).encode())
    assert n_bytes >= size_cap.MIN_BYTES_PER_INSTRUCTION * f.n_instructions()
    size_cap.check_estimate(f, n_bytes)  # a cap equal to the real size is never refused early
    with pytest.raises(size_cap.CodeSizeError):
        size_cap.check_source(f, codegen.generate_source(f), n_bytes - 1)


def test_mx_functions_are_not_estimated() -> None:
    m = ca.MX.sym("m", 200)
    f = ca.Function("mx_fn", [m], [ca.sin(m) * 2])
    size_cap.check_estimate(f, 1)  # no estimate for MX: nothing raised
