"""The Newton homotopy's last stage (the equations themselves) gets the iterations a path from a seed near a
singular point needs (flatmpc/flatness/inverse.py).

System: tests/natural_models/winch_trolley.py, a trolley and a winch hoisting a load on an elastic cable
(8 states, flat outputs the load's position, a Newton block of the inverse state map). The box's centre
has the cable slack (a singular point); with 30 iterations in every stage the inverse found no state for
rest points 10 m across and 5 m up from the start (40 m, 15 m), nor at (40 m, 20 m), so such a setpoint
was refused as unreachable.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import flatmpc

MODEL = Path(__file__).parent / "natural_models" / "winch_trolley.py"


@pytest.mark.slow  # the 8-state derivation with its Newton block: 8-25 s
def test_rest_points_of_a_taut_cable_invert() -> None:
    m = flatmpc.load_model(str(MODEL))
    maps = flatmpc.derive_flatness(m.system, n_samples=64)
    rest = m.module.rest_state
    p = maps._p(None)
    for x, z in [(30.0, 20.0), (40.0, 15.0), (40.0, 20.0), (31.0, 19.0), (28.0, 20.0), (30.0, 15.0)]:
        xs = rest(x, z)
        xv = np.array([xs[n] for n in m.system.state_names])
        zf = np.asarray(maps.to_flat(xv, np.zeros(0), p)).ravel()
        back = np.asarray(maps.from_flat(zf, np.zeros(0), p)).ravel()
        np.testing.assert_allclose(back, xv, rtol=1e-9, atol=1e-9, err_msg=f"rest point ({x}, {z}) m")
