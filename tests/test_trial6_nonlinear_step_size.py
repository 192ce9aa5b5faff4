"""The nonlinear-map C step keeps an MX part whose SX expansion would be too large to compile.

A vertical hydraulic cylinder whose servo valve follows the square-root orifice law (the input map
a bracketed Newton in the spool) generated 14 MB of C for the step at Np = 30 with the input map's
linearization and the hold's Jacobians expanded to SX; gcc did not finish in 600 s, on every run.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc.cgen.nonlinear_step import EXPAND_MAX_INSTRUCTIONS, _expanded


def _mapped(n_terms: int, n: int) -> ca.Function:
    """An MX Function that maps an SX body of about ``4 n_terms`` instructions over ``n`` columns."""
    x = ca.SX.sym("x")
    body = x
    for k in range(n_terms):
        body = ca.sin(body) * (1.0 + 1e-3 * k) + ca.sqrt(1.0 + body**2)
    inner = ca.Function("body", [x], [body])
    X = ca.MX.sym("X", 1, n)
    return ca.Function("mapped", [X], [inner.map(n)(X)])


def test_small_expansion_is_taken() -> None:
    f = _mapped(10, 5)
    g = _expanded(f)
    assert g.is_a("SXFunction")
    X = np.linspace(0.1, 0.9, 5).reshape(1, -1)
    np.testing.assert_allclose(np.asarray(g(X)), np.asarray(f(X)), rtol=1e-14)


def test_large_expansion_keeps_the_mx_function() -> None:
    f = _mapped(EXPAND_MAX_INSTRUCTIONS // 200, 60)     # ~4 * 100 instructions per column, 60 columns
    assert f.expand().n_instructions() > EXPAND_MAX_INSTRUCTIONS
    assert _expanded(f) is f


def _cylinder():
    from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
    from flatmpc.references import Setpoint

    x, v, p, u = (ca.SX.sym(n) for n in ("x", "v", "p", "u"))
    m, A, g, b, beta, V0, ps, pt, Kv, eps = (ca.SX.sym(n) for n in
                                              ("m", "A", "g", "b", "beta", "V0", "ps", "pt", "Kv", "eps"))
    s = 0.5 * (1 + ca.tanh(u / eps))
    q = Kv * u * (s * ca.sqrt(ps - p) + (1 - s) * ca.sqrt(p - pt))  # valve flow, smooth switch at u = 0
    system = FlatSystem(
        name="t6_cylinder",
        states=[Signal(x, "m", "piston", (0.02, 0.38)), Signal(v, "m/s", "velocity", (-0.5, 0.5)),
                Signal(p, "Pa", "chamber pressure", (1.0e6, 16.0e6))],
        inputs=[Signal(u, "-", "spool", (-1.0, 1.0), limits=(-1.0, 1.0))],
        parameters=[Parameter(m, 800.0, "kg"), Parameter(A, 2e-3, "m^2"), Parameter(g, 9.81, "m/s^2"),
                    Parameter(b, 4000.0, "N s/m"), Parameter(beta, 1.4e9, "Pa"), Parameter(V0, 1e-4, "m^3"),
                    Parameter(ps, 21e6, "Pa"), Parameter(pt, 0.3e6, "Pa"), Parameter(Kv, 1.6e-7, "m^3/(s sqrt(Pa))"),
                    Parameter(eps, 0.02, "-")],
        dynamics=[v, (A * p - m * g - b * v) / m, beta / (V0 + A * x) * (q - A * v)],
        flat_output=[x],
        output_names=["pos"],
    )
    p_hold = 800.0 * 9.81 / 2e-3
    scenario = Scenario(cost=CostWeights(Q={"x": 1e6, "v": 100.0, "p": 1e-12}, R=1.0 / 200.0**2),
                        Ts=0.002, Np=30, duration=0.02, x0={"x": 0.15, "v": 0.0, "p": p_hold},
                        reference=Setpoint({"pos": [(0.0, 0.15), (0.01, 0.20)]}))
    return system, scenario


@pytest.mark.compiled
@pytest.mark.slow
def test_servo_valve_cylinder_step_source_stays_compilable(monkeypatch: pytest.MonkeyPatch) -> None:
    from flatmpc.compiled import codegen
    from flatmpc.experiment import Experiment
    from flatmpc.model_loader import LoadedModel

    system, scenario = _cylinder()
    sizes: list[int] = []

    def capture(source: str, what: str):
        if "nonlinear state map" in what:
            sizes.append(len(source.encode()))
            return None, "stopped by the test after generating the source"
        return real(source, what)

    real = codegen.load_library
    monkeypatch.setattr(codegen, "load_library", capture)
    exp = Experiment.from_model(LoadedModel(system.name, Path(__file__), system, scenario, sys.modules[__name__]))
    # its state map is linear with an offset (the weight m g): taken as nonlinear, the kernel of this file
    exp = dataclasses.replace(exp, maps=dataclasses.replace(exp.maps, state_map_kind="affine", linear_state_map=None))
    c = exp.make_controller("mpc-df")
    assert sizes, "the nonlinear-map C step was not generated"
    assert sizes[0] < 4_000_000, f"{sizes[0] / 1e6:.1f} MB of C for a 3-state step"
    assert c.engine == "python" and "stopped by the test" in (c.engine_reason or "")
