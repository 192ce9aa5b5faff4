"""Exports of different controllers link into one program: the kernel's C names carry the tag.

Each exported kernel has its sizes compiled in; two exports sharing a kernel function's name would,
linked together, run one definition for both (a static archive gives the first one, shared libraries
interpose). ``<tag>_names.h`` prefixes every external name of the kernel's translation unit with the
tag: here the quarter car's highway_bump (the step with rows, linear map) and the maglev (the
nonlinear-map step), compiled, share no global symbol but CasADi's standard helpers.
"""

from __future__ import annotations

import subprocess
from dataclasses import replace
from pathlib import Path

import pytest

from flatmpc.experiment import Experiment
from flatmpc.export import compiler_or_reason, export_mpc_df

NATURAL = Path(__file__).parent / "natural_models"
CC, WHY = compiler_or_reason()
pytestmark = [pytest.mark.compiled, pytest.mark.slow,  # two exports and four compiles: 9-20 s
              pytest.mark.skipif(CC is None, reason=f"no C compiler, the exported C cannot be built: {WHY}")]


def _globals(out: Path, tag: str) -> set[str]:
    """The global symbols the export's controller and kernel units define (compiled at -O0)."""
    names: set[str] = set()
    for unit in (f"{tag}.c", f"{tag}_kernel.c"):
        obj = out / (unit[:-2] + ".o")
        subprocess.run([*CC, "-O0", "-std=c99", "-Idaqp", "-c", unit, "-o", obj.name], cwd=out, check=True,
                       capture_output=True)
        nm = subprocess.run(["nm", "-g", "--defined-only", obj.name], cwd=out, check=True, capture_output=True,
                            text=True).stdout
        names |= {line.split()[-1] for line in nm.splitlines() if len(line.split()) == 3}
    return names


def test_two_exported_kernels_share_no_symbol(tmp_path: Path) -> None:
    bump = Experiment.from_model("quarter_car", scenario="highway_bump", command="export", duration=0.05)
    mag = Experiment.from_model(str(NATURAL / "maglev.py"), scenario="coil_start", duration=0.02,
                                limits={"u": (0.0, 15.0)}, command="export")
    mag = replace(mag, scenario=replace(mag.scenario, Np=10))
    a = export_mpc_df(bump.make_controller("mpc-df", engine="python", solver="daqp"), tmp_path / "a",
                      experiment=bump)
    b = export_mpc_df(mag.make_controller("mpc-df", engine="python", solver="daqp"), tmp_path / "b",
                      experiment=mag)
    ta, tb = a.data.tag, b.data.tag
    assert ta != tb
    header = (a.out_dir / f"{ta}_names.h").read_text()
    assert f"#define flatmpc_rows_step_step {ta}_flatmpc_rows_step_step" in header
    assert f"#define cd_run {ta}_cd_run" in header  # the re-condensing's sizes are compiled in
    ga, gb = _globals(a.out_dir, ta), _globals(b.out_dir, tb)
    assert f"{ta}_flatmpc_force_qp_first" in ga and f"{tb}_flatmpc_force_qp_first" in gb
    shared = ga & gb
    # CasADi's own helpers (copy, fmin, ...): the same code in every generated source
    assert all(n.startswith("flatmpc_kernel_cg_") for n in shared), sorted(shared)
    assert all(n.startswith(f"{ta}_") or n.startswith("flatmpc_kernel_cg_") for n in ga), sorted(ga)[:10]
