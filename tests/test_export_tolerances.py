"""The replay tolerances an export's ``make test`` and ``--check`` apply (flatmpc/cgen/render_rows.py).

u: max(1e-9, NU eps cond(Hsoft)) always. The plan: the same for a linear state map; for a nonlinear one
(the iterations along the plan, ``reals["lin_tol"]``) the larger of that and linearization_tol, written
into the Makefile's TOL_PLAN and the CMake test, each with its reason.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from flatmpc.cgen import render_rows


@pytest.fixture()
def conditioning(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(render_rows, "rows_tolerance", lambda d: (d.tol, "the QP's conditioning"))


@pytest.mark.usefixtures("conditioning")
@pytest.mark.parametrize(("tol", "reals", "expected"), [
    ("1e-09", {}, "1e-09"),                        # a linear state map: no iterations
    ("1e-09", {"lin_tol": 1e-3}, "0.001"),          # the iterations' tolerance, above the conditioning's
    ("1e-09", {"lin_tol": 1e-12}, "1e-09"),         # a tighter stopping tolerance: the conditioning's
    ("2e-07", {"lin_tol": 1e-8}, "2e-07"),
])
def test_the_plans_tolerance(tol: str, reals: dict, expected: str) -> None:
    d = SimpleNamespace(tol=tol, reals=reals, tag="t", system_name="s")
    got, why = render_rows.plan_tolerance(d)
    assert got == expected
    assert ("linearization_tol" in why) == (got != tol)


@pytest.mark.usefixtures("conditioning")
def test_the_makefile_and_cmake_take_both(monkeypatch: pytest.MonkeyPatch) -> None:
    d = SimpleNamespace(tol="1e-09", reals={"lin_tol": 1e-3}, tag="t", system_name="s")
    make = render_rows._template("Makefile_rows.in", d)
    assert "TOL_U ?= 1e-09" in make and "TOL_PLAN ?= 0.001" in make
    assert "linearization_tol = 0.001" in make and "the QP's conditioning" in make
    cmake = render_rows._template("CMakeLists_rows.txt.in", d)
    assert "replay.bin 1e-09 0.001)" in cmake and "@TOL" not in make + cmake
