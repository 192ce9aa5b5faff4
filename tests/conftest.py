"""Shared fixtures: generic and small (subfolders add their own conftest files)."""

from __future__ import annotations

import os

# One BLAS thread per test process: the run has one process per core (pytest-xdist), and OpenBLAS's
# own threads on top of that spin against each other (scipy's expm took 150 ms instead of 1 ms on a
# loaded 2-core machine). Set before numpy is first imported, in each worker; a value the user set wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from flatmpc.flatness import FlatnessMaps, derive_flatness  # noqa: E402
from flatmpc.model_loader import LoadedModel, load_model  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]

_USER_FAST_MODE = os.environ.get("FLATMPC_FAST_MODE")
"""FLATMPC_FAST_MODE as the test run was started with (None: unset)."""


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "compiled: tests the generated-C path (FastFunction compiled, the C step): runs with FLATMPC_FAST_MODE as the "
        "run was started with (unset: 'auto', which compiles); every other test runs with FLATMPC_FAST_MODE=buffer "
        "unless the run sets it, so that only these pay for compiling",
    )


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    """Before any fixture of the test: the evaluation path it runs on (the 'compiled' marker)."""
    if _USER_FAST_MODE is not None:
        os.environ["FLATMPC_FAST_MODE"] = _USER_FAST_MODE
    elif item.get_closest_marker("compiled") is not None:
        os.environ.pop("FLATMPC_FAST_MODE", None)
    else:
        os.environ["FLATMPC_FAST_MODE"] = "buffer"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository's root folder."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def loaded_model() -> Callable[[str], LoadedModel]:
    """``loaded_model(name)``: a bundled model, loaded once per session."""
    cache: dict[str, LoadedModel] = {}

    def get(name: str) -> LoadedModel:
        if name not in cache:
            cache[name] = load_model(name)
        return cache[name]

    return get


@pytest.fixture(scope="session")
def derived_maps(loaded_model: Callable[[str], LoadedModel]) -> Callable[[str], FlatnessMaps]:
    """``derived_maps(name)``: the flatness maps of a bundled model (default options), once per session."""
    cache: dict[str, FlatnessMaps] = {}

    def get(name: str) -> FlatnessMaps:
        if name not in cache:
            cache[name] = derive_flatness(loaded_model(name).system)
        return cache[name]

    return get
