"""The vendored DAQP C sources (flatmpc/cgen/vendor/daqp) against the installed daqp wheel.

Every ``setup`` / ``update`` / ``solve`` of the wheel's ``daqp.Model`` inside MPC-DF's QP backend
is mirrored onto :class:`flatmpc.cgen.daqp_c.CompiledDaqp` during whole closed loops, so the C
solver sees exactly the sequence of QPs (and keeps its own working set between them, as the
generated kernel will); the solutions must agree to 1e-9 relative at every solve.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.cgen.daqp_c import DAQP_DIR, DAQP_UPDATE, CompiledDaqp, daqp_texts
from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment

MODELS = Path(__file__).with_name("natural_models")

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")

_BITS = {"H": DAQP_UPDATE["Rinv"], "A": DAQP_UPDATE["M"], "f": DAQP_UPDATE["v"], "bupper": DAQP_UPDATE["d"],
         "blower": DAQP_UPDATE["d"], "sense": DAQP_UPDATE["sense"]}


class _Mirror:
    """A ``daqp.Model`` stand-in: the wheel's model and the compiled C one, fed the same data."""

    def __init__(self, model, H, f, A, bu, bl, sense, settings) -> None:
        n, m = H.shape[0], bu.shape[0]
        self.model = model
        self.c = CompiledDaqp(n, m, m - A.shape[0], settings["primal_tol"], settings["iter_limit"])
        self._write(H=H, f=f, A=A, bupper=bu, blower=bl, sense=sense)
        assert self.c.setup() >= 0
        self.mask = 0
        self.worst = 0.0
        self.solves = 0

    def _write(self, **kw: np.ndarray) -> int:
        mask = 0
        for k, v in kw.items():
            buf = getattr(self.c, k)
            if k == "A" and v.size == 0:
                continue
            buf[...] = np.asarray(v).reshape(buf.shape)
            mask |= _BITS[k]
        return mask

    def setup(self, H, f, A, bu, bl, sense):  # a reset: both set up again (cold)
        self._write(H=H, f=f, A=A, bupper=bu, blower=bl, sense=sense)
        assert self.c.setup() >= 0
        self.mask = 0
        return self.model.setup(H, f, A, bu, bl, sense)

    def soft_weights(self, **kw: np.ndarray) -> None:
        self.c.soft_weights(**kw)
        self.model.soft_weights(**kw)

    def update(self, **kw: np.ndarray) -> int:
        self.mask |= self._write(**kw)
        return self.model.update(**kw)

    def solve(self):
        x, fval, flag, info = self.model.solve()
        cflag, _ = self.c.solve(self.mask)
        self.mask = 0
        assert cflag == flag, (cflag, flag)
        err = float(np.max(np.abs(self.c.x - x)) / (1.0 + np.max(np.abs(x))))
        self.worst = max(self.worst, err)
        self.solves += 1
        return x, fval, flag, info


def _mirrored_run(exp: Experiment, **opts: object) -> _Mirror:
    c = exp.make_controller("mpc-df", engine="python", **opts)
    inner = getattr(c.qp, "inner", c.qp)
    assert inner.name == "daqp"
    s = inner._d.settings
    mirror = _Mirror(inner._d, inner._H, inner._g, inner._Ad, inner._bu, inner._bl, inner._sense, s)
    if hasattr(inner, "_w"):  # soft rows on DAQP's own soft constraints (flatmpc.qp.daqp_soft)
        mirror.c.soft_weights(rho_l=inner._rho, rho_u=inner._rho, w_l=inner._w, w_u=inner._w)
    inner._d = mirror
    exp.run(c)
    return mirror


def test_vendored_sources_are_complete_and_licensed() -> None:
    texts = daqp_texts()
    assert len(texts) == 26 and all(t.strip() for t in texts)
    assert "MIT" in (DAQP_DIR / "LICENSE").read_text()
    assert "0.11.0" in (DAQP_DIR / "README.md").read_text()


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "opts"), [
    ("quarter_car", "highway_bump", {}),
    (str(MODELS / "tanh_motor.py"), "speed_limit", {}),
    ("half_car", None, {"Np": 10}),
])
def test_compiled_daqp_equals_the_wheel_along_a_closed_loop(model: str, scenario: str | None, opts: dict) -> None:
    exp = Experiment.from_model(model, **({"scenario": scenario} if scenario else {}))
    m = _mirrored_run(exp, **opts)
    assert m.solves >= 100
    assert m.worst <= 1e-9, m.worst


@needs_cc
def test_compiled_daqp_reports_an_infeasible_qp() -> None:
    c = CompiledDaqp(2, 3, 2, 1e-9, 100)
    c.H[:] = np.eye(2)
    c.A[:] = [[1.0, 1.0]]
    c.bupper[:] = [1.0, 1.0, 5.0]
    c.blower[:] = [-1.0, -1.0, 4.0]  # x1 + x2 >= 4 with |x_i| <= 1
    assert c.setup() >= 0
    flag, _ = c.solve()
    assert flag == -1
    c.blower[2] = 0.5
    flag, _ = c.solve(DAQP_UPDATE["d"])
    assert flag == 1 and np.allclose(c.x, [0.25, 0.25], atol=1e-12)
