"""docs/export_c.md against a generated library: its C API snippet compiles, its struct sizes are the
library's; ``make test`` states the single-precision tolerance and goes on to ``bench`` when the float
build misses it; a replay of a run at rest is flagged as checking nothing."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import flatmpc
from flatmpc.export import build_program, compiler_or_reason, export_mpc_df, load_library, run_program, write_replay

CC, WHY = compiler_or_reason()
pytestmark = pytest.mark.skipif(CC is None, reason=f"no C compiler, the exported C cannot be built: {WHY}")
DOC = Path(__file__).resolve().parents[1] / "docs" / "export_c.md"
if not DOC.is_file():  # the sdist ships no docs/
    pytest.skip("docs/export_c.md is not shipped here", allow_module_level=True)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory):
    """model -> ExportResult (the model's scenario, DAQP reference), exported once per module."""
    cache: dict[str, object] = {}

    def get(model: str):
        if model not in cache:
            exp = flatmpc.Experiment.from_model(model)
            ctrl = exp.make_controller("mpc-df", solver="daqp")
            cache[model] = export_mpc_df(ctrl, tmp_path_factory.mktemp(model), experiment=exp)
        return cache[model]

    return get


def _c_blocks() -> list[str]:
    return re.findall(r"```c\n(.*?)```", DOC.read_text(), flags=re.DOTALL)


def test_the_c_api_snippet_compiles_against_the_generated_header(exported, tmp_path: Path) -> None:
    res = exported("quarter_car")
    blocks = [b for b in _c_blocks() if f'#include "{res.tag}.h"' in b]
    assert blocks, "docs/export_c.md has no C block including the quarter car's header"
    for i, block in enumerate(blocks):
        src = tmp_path / f"snippet_{i}.c"
        src.write_text(block)
        out = subprocess.run([*CC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-I", str(res.out_dir), "-c",
                              str(src), "-o", str(tmp_path / f"snippet_{i}.o")], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        for prec in ("-DFLATMPC_SINGLE",):
            out = subprocess.run([*CC, "-std=c99", "-Wall", "-Werror", prec, "-I", str(res.out_dir), "-c", str(src),
                                  "-o", str(tmp_path / f"snippet_{i}_f.o")], capture_output=True, text=True)
            assert out.returncode == 0, out.stderr


@pytest.mark.parametrize("model", ["quarter_car", "flexible_joint"])
def test_the_documented_struct_sizes_are_the_librarys(model: str, exported) -> None:
    import ctypes

    res = exported(model)
    fn = getattr(load_library(res).lib, f"{res.tag}_sizeof")
    fn.restype = ctypes.c_ulong
    size = int(fn())
    text = DOC.read_text()
    label = "the quarter car" if model == "quarter_car" else "flexible_joint"
    stated = {int(n) for n in re.findall(rf"(\d+) B (?:for )?{label}", text)}
    assert stated == {size}, (stated, size)


def test_make_test_states_the_single_tolerance_and_goes_on_to_bench(exported) -> None:
    make = shutil.which("make")
    if make is None:
        pytest.skip("make not found")
    res = exported("quarter_car")
    assert re.search(r"single precision: max\(1e-3, 10 eps_float cond\(Hs\)\) with cond\(Hs\) = \S+",
                     (res.out_dir / "Makefile").read_text())
    out = subprocess.run([make, "-C", str(res.out_dir), f"CC={' '.join(CC)}", "test", "bench", "TOL_U_F32=1e-12",
                          "REPEATS=1"], capture_output=True, text=True, timeout=600)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text
    assert "warning: single precision does not meet TOL_U_F32 = 1e-12" in text
    assert re.search(r"all steps\s+\d+ steps\s+median", text), text  # bench ran after the single miss
    strict = subprocess.run([make, "-C", str(res.out_dir), f"CC={' '.join(CC)}", "test_single", "TOL_U_F32=1e-12"],
                            capture_output=True, text=True, timeout=600)
    assert strict.returncode != 0


def test_a_replay_at_rest_is_flagged(exported, tmp_path: Path) -> None:
    res = exported("quarter_car")
    rec = res.recording
    rest = type(rec)(np.zeros_like(rec.x), np.zeros_like(rec.dbar), np.zeros_like(rec.preview), np.zeros_like(rec.u),
                     np.zeros_like(rec.v), np.zeros_like(rec.status))
    path = write_replay(tmp_path / "rest.bin", rest)
    _, out = run_program(build_program(res.out_dir, res.tag, "test"), str(path), "1e-9", "1e-9")
    assert "warning: the recorded run is at rest" in out, out
    _, out = run_program(build_program(res.out_dir, res.tag, "test"), str(res.files["replay"]), "1e-9", "1e-9")
    assert "at rest" not in out and "PASS" in out, out
