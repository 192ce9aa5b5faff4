"""The C step with rows on a nonlinear state map, on two systems of our own the other tests do not cover:

* ``lagged_carts`` (tests/natural_models/): MIMO (two force commands, both limits binding on the slope, a soft
  speed limit), tanh friction in the state map;
* ``fluid_heater``: a reference (a setpoint step the flow limit cannot reach) and a soft limit on a named
  quantity (the jacket's heat flux), ending where the decoupling is 0.5 % of its value at the box's cold end.

Both steps are fed the Python step's own closed loop, state by state: u and the plan equal to 1e-9 of their
largest entry, the same re-discretizations and events.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment

NATURAL = Path(__file__).parent / "natural_models"

pytestmark = [pytest.mark.compiled, pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")]


def _lockstep(exp: Experiment, **opts: object) -> tuple[object, object, np.ndarray, float, float]:
    cp = exp.make_controller("mpc-df", engine="python", **opts)
    cc = exp.make_controller("mpc-df", engine="c", **opts)
    seen: list[tuple] = []

    class Recorder:
        def __getattr__(self, name: str) -> object:
            return getattr(cp, name)

        def reset(self) -> None:
            cp.reset()
            seen.clear()

        def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
            seen.append((t, x.copy(), dbar.copy(), preview.copy()))
            return cp.step(t, x, dbar, preview)

    exp.run(Recorder())
    cp.reset()
    U, P = [[], []], [[], []]
    for t, x, d, p in seen:
        for j, c in enumerate((cp, cc)):
            U[j].append(np.array(c.step(t, x, d, p)))
            P[j].append(np.array(c.ws.plan))
    u, plan = np.array(U), np.array(P)
    du = float(np.max(np.abs(u[1] - u[0])) / np.max(np.abs(u[0])))
    dplan = float(np.max(np.abs(plan[1] - plan[0])) / np.max(np.abs(plan[0])))
    return cp, cc, u[0], du, dplan


@pytest.mark.parametrize(("model", "duration", "every_step"), [
    pytest.param("lagged_carts", 1.0, False, marks=pytest.mark.slow),  # 11 s with its first compile
    ("fluid_heater", 30.0, False),
    pytest.param("fluid_heater", 30.0, True, marks=pytest.mark.slow),  # the same library, one more closed loop
])
def test_the_c_step_equals_the_python_step(model: str, duration: float, every_step: bool) -> None:
    """Also with the chain's iterations on every step (``chain_every_step``), where the heater's hold is
    re-discretized along the plan; by default its steps continue the samples' converged plan and the chain
    runs where they do not."""
    exp = Experiment.from_model(str(NATURAL / f"{model}.py"), duration=duration)
    cp, cc, u, du, dplan = _lockstep(exp, chain_every_step=every_step)
    assert cc.engine == "c" and cc._engine.nonlinear and cp.engine == "python"
    assert du <= 1e-9 and dplan <= 1e-9, (du, dplan)
    assert cc.n_hold_updates == cp.n_hold_updates
    assert cp.n_hold_updates > 0 or not every_step
    assert [(e.step, e.kind) for e in cc.events] == [(e.step, e.kind) for e in cp.events]
    at_limit = np.isclose(u, cp.u_min, rtol=0, atol=1e-9) | np.isclose(u, cp.u_max, rtol=0, atol=1e-9)
    assert np.all(at_limit.sum(axis=0) >= 3), at_limit.sum(axis=0)  # every input's limit binds
