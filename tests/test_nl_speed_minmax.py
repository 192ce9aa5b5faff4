"""The nonlinear-map C step's generated C (flatmpc/cgen/nonlinear_step.py): ``casadi_fmin``/``casadi_fmax``
written inline where the C library is glibc on x86-64 are bitwise libm's ``fmin``/``fmax`` (zeros of both
signs, NaN, infinities, subnormals, random pairs), and the rewrite changes only those two bodies.
"""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path

import casadi as ca
import pytest

from flatmpc.cgen.force_qp import casadi_source
from flatmpc.cgen.nonlinear_step import _MINMAX, _inline_minmax
from flatmpc.compiled.codegen import find_compiler

_CHECK = r"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
static double mn(double x, double y) { return @FMIN@; }
static double mx(double x, double y) { return @FMAX@; }
static int same(double a, double b) { return !memcmp(&a, &b, sizeof a) || (a != a && b != b); }
int main(void) {
  volatile double v[] = {0.0, -0.0, 1.0, -1.0, NAN, -NAN, INFINITY, -INFINITY, 1e-310, -1e-310, 2.5, 2.5};
  int n = sizeof v / sizeof v[0], i, j, bad = 0;
  for (i = 0; i < n; i++)
    for (j = 0; j < n; j++) bad += !same(fmin(v[i], v[j]), mn(v[i], v[j])) + !same(fmax(v[i], v[j]), mx(v[i], v[j]));
  srand(7);
  for (i = 0; i < 200000; i++) {
    volatile double x = (rand() % 2001 - 1000) * 0.5, y = (rand() % 2001 - 1000) * 0.5;
    bad += !same(fmin(x, y), mn(x, y)) + !same(fmax(x, y), mx(x, y));
  }
  printf("%d\n", bad);
  return 0;
}
"""


def test_the_rewrite_touches_the_min_and_max_bodies_only() -> None:
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    src = casadi_source({"t_minmax": ca.Function("t_minmax", [x, y], [ca.fmin(x, y) + ca.fmax(x, y) + x * y])})
    out = _inline_minmax(src)
    assert out != src and out.count("defined(__GLIBC__) && defined(__x86_64__)") == 2
    assert all(f"return {e};" in out for e in _MINMAX.values())
    assert out.replace("#elif", "#else").count("return fmin(x, y);") == src.count("return fmin(x, y);")


@pytest.mark.skipif(find_compiler()[0] is None or platform.machine() not in ("x86_64", "AMD64"),
                    reason="no C compiler, or not x86-64 (the inline bodies are used on glibc x86-64 only)")
def test_the_inline_bodies_are_bitwise_libms(tmp_path: Path) -> None:
    libc = subprocess.run(["ldd", "--version"], capture_output=True, text=True).stdout.lower()
    if "glibc" not in libc and "gnu libc" not in libc:
        pytest.skip("not glibc")
    cc = list(find_compiler()[0])  # the command (a list: a wrapper may precede it)
    c = tmp_path / "minmax.c"
    c.write_text(_CHECK.replace("@FMIN@", _MINMAX["fmin"]).replace("@FMAX@", _MINMAX["fmax"]))
    for opt in ("-O1", "-O3"):
        exe = tmp_path / f"minmax{opt}"
        subprocess.run([*cc, opt, "-o", str(exe), str(c), "-lm"], check=True, capture_output=True)
        assert subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.strip() == "0"
