"""Exports of different controllers link into one program: the kernel's C names carry the tag.

Each exported kernel has its sizes compiled in; two exports sharing a kernel function's name would,
linked together, run one definition for both (a static archive gives the first one, shared libraries
interpose). ``<tag>_names.h`` prefixes every external name of the kernel's translation unit with the
tag, CasADi's helpers (casadi_sq, casadi_fmax, ...) through its CODEGEN_PREFIX: here the quarter car's
highway_bump (the step with rows, linear map) and the maglev (the nonlinear-map step), compiled, share no
global symbol, and a program linked against both libraries initializes and runs each.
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
    assert not ga & gb, sorted(ga & gb)
    assert all(n.startswith(f"{ta}_") for n in ga), sorted(n for n in ga if not n.startswith(f"{ta}_"))[:10]
    assert f"{ta}_cg_fmax" in ga or f"{ta}_cg_sq" in ga  # CasADi's helpers carry the tag too
    # one program linked against both static libraries (DAQP's objects are the same code in both archives)
    for out, tag in ((a.out_dir, ta), (b.out_dir, tb)):
        subprocess.run(["make", "-s", "-C", str(out), f"lib{tag}.a"], check=True, capture_output=True)
    main = tmp_path / "two.c"
    main.write_text(f"""#include <stdio.h>
#include <stdlib.h>
#include "{ta}.h"
#include "{tb}.h"
int main(void) {{
  {ta}_t* a = calloc(1, {ta}_sizeof());
  {tb}_t* b = calloc(1, {tb}_sizeof());
  int ok = a && b && {ta}_init(a) == 0 && {tb}_init(b) == 0;
  printf("%d\\n", ok);
  if (a) {ta}_free(a);
  if (b) {tb}_free(b);
  free(a); free(b);
  return ok ? 0 : 1;
}}
""")
    exe = tmp_path / "two"
    subprocess.run([*CC, "-std=c99", f"-I{a.out_dir}", f"-I{b.out_dir}", str(main), str(a.out_dir / f"lib{ta}.a"),
                    str(b.out_dir / f"lib{tb}.a"), "-lm", "-o", str(exe)], check=True, capture_output=True, text=True)
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and run.stdout.strip() == "1", (run.stdout, run.stderr)
