"""The derive summary's conditioning verdict, structural zeros and the constants of cancelled inputs.

* A pitch-axis satellite of our own (one reaction wheel, gravity-gradient torque, flat output the
  total momentum h, relative degree 3): dx/dz at a 250 rad/s wheel bias has entries from 4e2 to 2e8
  because h_d1 and h_d2 are torques of 1e-5 N m; its condition number in the signals' units is 1e9,
  which the summary had called "singular to rounding ... unbounded gains". With each state per its
  range width and each z_j per its span over the box it is about 1.4: well conditioned, and the
  summary says the large number comes from the units. The propeller cart of tests/natural_models at
  its box centre (n = 0, where to_flat's Jacobian is singular) stays singular after the scaling.
* Structural zeros of the decoupling matrix (our twin tanks, lagged carts) printed as CasADi's "00".
* An averaged boost converter of our own with duty d in [0.1, 0.7]: d cancels in the energy's first
  derivative and the chain holds it at 0.4, which showed as an unexplained constant 0.6 = 1 - d in
  energy_d1; the cancellation line now says which value the expressions take.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc import FlatSystem, Parameter, Signal
from flatmpc.flatness import derive_flatness
from flatmpc.flatness.summary import _conditioning, _state_map_linearization, _z_spans, render_summary
from flatmpc.model_loader import load_model

MODELS = Path(__file__).with_name("natural_models")
X_SAT = np.array([0.1, 0.0, 250.0])  # 0.1 rad pitch, at rest, the wheel at 250 rad/s


def _satellite() -> FlatSystem:
    th, w, Om, tau = (ca.SX.sym(n) for n in ("theta", "w", "Om", "tau"))
    J, Jw, n, dI = (ca.SX.sym(s) for s in ("J", "Jw", "n", "dI"))
    w_dot = (-1.5 * n**2 * dI * ca.sin(2 * th) - tau) / J
    return FlatSystem(
        name="pitch_axis",
        states=[Signal(th, "rad", "pitch", (-0.5, 0.5)), Signal(w, "rad/s", "body rate", (-0.03, 0.03)),
                Signal(Om, "rad/s", "wheel speed", (-500.0, 500.0))],
        inputs=[Signal(tau, "N m", "wheel torque", (-0.04, 0.04))],
        parameters=[Parameter(J, 20.0, "kg m^2"), Parameter(Jw, 5e-3, "kg m^2"),
                    Parameter(n, 1.05e-3, "rad/s"), Parameter(dI, 6.0, "kg m^2")],
        dynamics=[w, w_dot, tau / Jw - w_dot],
        flat_output=[J * w + Jw * (w + Om)],
        output_names=["h"],
    )


def _boost() -> FlatSystem:
    i, v, d = (ca.SX.sym(n) for n in ("i", "v", "d"))
    L, C, R, Vin = (ca.SX.sym(n) for n in ("L", "C", "R", "Vin"))
    return FlatSystem(
        name="boost_own",
        states=[Signal(i, "A", "inductor current", (0.5, 6.0)), Signal(v, "V", "output voltage", (10.0, 36.0))],
        inputs=[Signal(d, "1", "duty cycle", (0.1, 0.7))],
        parameters=[Parameter(L, 150e-6, "H"), Parameter(C, 330e-6, "F"), Parameter(R, 18.0, "ohm"),
                    Parameter(Vin, 9.0, "V")],
        dynamics=[(Vin - (1 - d) * v) / L, ((1 - d) * i - v / R) / C],
        flat_output=[L * i**2 / 2 + C * v**2 / 2],
        output_names=["energy"],
    )


def _cond_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if "cond(dx/dz)" in ln]
    assert len(lines) == 1, text
    return lines[0]


def test_a_condition_number_from_units_is_reported_as_such():
    maps = derive_flatness(_satellite())
    x, S, _ = _state_map_linearization(maps, X_SAT, "the start")
    raw, scaled = _conditioning(maps, x, S)
    assert raw > 1e8 and scaled < 3.0, (raw, scaled)
    # the scaled number by hand: rows per the states' range widths, columns per the z spans over the box
    width = np.array([1.0, 0.06, 1000.0])
    spans = _z_spans(maps)
    # h = J w + Jw (w + Om) spans 6.2 N m s between the box's corners; 256 Sobol points come within 10 %
    assert 0.9 * 6.2003 < spans[0] <= 6.2003
    assert scaled == pytest.approx(np.linalg.cond(np.diag(1 / width) @ S @ np.diag(spans)), rel=1e-12)
    line = _cond_line(render_summary(maps, X_SAT, "the start"))
    assert "singular to rounding" not in line and "comes from the units" in line
    assert f"{raw:.3g}" in line and f"{scaled:.3g}" in line


def test_a_singular_jacobian_stays_singular_after_scaling():
    maps = derive_flatness(load_model(str(MODELS / "prop_cart.py")).system)
    text = render_summary(maps)  # linearized at the box's centre, on the singular set
    line = _cond_line(text)
    assert "singular to rounding" in line and "comes from the units" not in line
    _, scaled = (float(v) for v in re.findall(r"= (\S+) in the signals' units, (\S+) with", line)[0])
    assert not scaled < 1.0 / math.sqrt(np.finfo(float).eps)


def test_a_well_conditioned_map_says_nothing():
    maps = derive_flatness(load_model(str(MODELS / "reaction_wheel.py")).system)
    assert "cond(dx/dz)" not in render_summary(maps, np.array([0.1, 0.0, 50.0]), "a point")


@pytest.mark.parametrize("model", ["twin_tanks", "lagged_carts"])
def test_structural_zeros_of_the_decoupling_matrix_print_as_0(model: str):
    maps = derive_flatness(load_model(str(MODELS / f"{model}.py")).system)
    line = next(ln for ln in render_summary(maps).splitlines() if "decoupling matrix dv/du" in ln)
    assert not re.search(r"(?<![\w.@])00(?![\w.])", line), line
    assert re.search(r"\[0, ", line) and re.search(r", 0\]", line), line


def test_a_cancelled_input_names_the_value_the_expressions_take():
    maps = derive_flatness(_boost())
    text = render_summary(maps)
    cancel = next(ln for ln in text.splitlines() if "cancel algebraically" in ln)
    assert cancel.strip().startswith("energy^(1): the terms in d cancel")
    assert "take d = 0.4, the centre of its range" in cancel
    # the expressions do not depend on the value it takes
    z1 = ca.Function("z1", [maps.system.x, maps.system.p], [maps.z_expr[1]])
    i, v, Vin, R = 2.0, 20.0, 9.0, 18.0
    assert float(z1([i, v], maps.system.p_default)) == pytest.approx(i * Vin - v**2 / R, rel=1e-12)


def test_an_input_held_at_zero_adds_no_note():
    maps = derive_flatness(load_model(str(MODELS / "reaction_wheel.py")).system)
    cancel = next(ln for ln in render_summary(maps).splitlines() if "cancel algebraically" in ln)
    assert cancel.rstrip().endswith("(checked by value on the box)")
