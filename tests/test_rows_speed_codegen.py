"""The generated CasADi code of the C step with rows (flatmpc/cgen/force_qp.py ``casadi_source``): compiled at
-O2 with its internal helpers hidden (so that a library built at -O1 inlines them), its entry points visible,
and a generated source over the size rule's limit left to the library's flags."""

from __future__ import annotations

import casadi as ca
import pytest

from flatmpc.cgen.force_qp import casadi_source
from flatmpc.compiled.codegen import find_compiler
from flatmpc.compiled.toolchain import LARGE_SOURCE_BYTES
from flatmpc.experiment import Experiment

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")
pytestmark = pytest.mark.compiled


@needs_cc
def test_the_step_library_exports_its_entry_points_and_hides_the_helpers() -> None:
    exp = Experiment.from_model("quarter_car", scenario="highway_bump")
    c = exp.make_controller("mpc-df", engine="c")
    lib = c._engine.k._lib
    for name in ("flatmpc_rows_step_step", "flatmpc_step_holdjac", "flatmpc_step_umap", "flatmpc_rows_alpha",
                 "flatmpc_res_sample", "flatmpc_res_sample_work"):
        assert hasattr(lib, name), name
    for helper in ("sq", "copy", "clear", "densify"):
        assert not hasattr(lib, f"flatmpc_kernel_cg_{helper}"), helper


def test_a_large_generated_source_keeps_the_library_flags() -> None:
    x = ca.SX.sym("x", 3)
    small = casadi_source({"flatmpc_small": ca.Function("f", [x], [ca.sin(x) * x])})
    assert 'optimize("O2"' in small and "visibility push(hidden)" in small and small.rstrip().endswith("#endif")
    n = 1
    while True:  # a function whose generated C is over the limit
        y = x
        for _ in range(n):
            y = ca.sin(y) * y + ca.cos(y)
        big = casadi_source({"flatmpc_big": ca.Function("g", [x], [y])})
        if len(big.encode()) > LARGE_SOURCE_BYTES:
            break
        n *= 4
    assert "optimize(" not in big and "visibility push" not in big
