"""An input whose gain vanishes at its limit: the flat input v asked beyond what the input reaches.

Own test systems (not bundled):

* ``press(n)``: n pneumatic rams on hardening springs, each chamber fed through a quick-opening valve,
  ``P' = Q sqrt(u) - leak P``, ``m q'' = A P - k q - kn q^3 - c q' (- kc (q1 - q2) for two)``; flat
  outputs the ram positions (relative degree 3), u in [0, 1]. Started at rest with the valves closed
  (u = 0, where dv/du is infinite and the linearized input rows do not bound v): an aggressive plan asks
  v = q''' beyond what a fully open valve gives at rest (Q A / m = 4000 m/s^3) and beyond the
  inverse's reach (2^7 x the valve's range), so the input map returns NaN;
* ``chiller``: one temperature cooled through a square-root valve, ``C T' = h (Ta - T) - Q sqrt(u)``:
  v = T' falls as u opens (the direction reversed).

Oracle: ``flat_input(x, u)`` at the limits, in closed form here (``Q sqrt(u) A / m`` at rest).
"""

from __future__ import annotations

import dataclasses
import math
import sys

import casadi as ca
import numpy as np
import pytest

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.controllers.input_guard import InputGuard
from flatmpc.controllers.input_reach import InputReach
from flatmpc.errors import FlatnessDomainError
from flatmpc.experiment import Experiment
from flatmpc.flatness import derive_flatness
from flatmpc.model_loader import LoadedModel
from flatmpc.references import Setpoint

V_OPEN = 40.0 * 200.0 / 2.0  # Q A / m: q''' at rest with the valve fully open [m/s^3]


def press(n: int = 1) -> FlatSystem:
    q = [ca.SX.sym(f"q{i + 1}") for i in range(n)]
    w = [ca.SX.sym(f"w{i + 1}") for i in range(n)]
    P = [ca.SX.sym(f"P{i + 1}") for i in range(n)]
    u = [ca.SX.sym(f"u{i + 1}") for i in range(n)]
    m, A, Q, lk, k, kn, c, kc = (ca.SX.sym(s) for s in ("m", "A", "Q", "leak", "k", "kn", "c", "kc"))
    states, dyn = [], []
    for i in range(n):
        states += [Signal(q[i], "m", f"ram {i + 1} position", (-0.01, 0.05)),
                   Signal(w[i], "m/s", f"ram {i + 1} speed", (-0.5, 0.5)),
                   Signal(P[i], "bar", f"chamber {i + 1} pressure", (0.0, 5.0))]
        link = -kc * (q[i] - q[1 - i]) if n == 2 else 0
        dyn += [w[i], (A * P[i] - k * q[i] - kn * q[i] ** 3 - c * w[i] + link) / m, Q * ca.sqrt(u[i]) - lk * P[i]]
    return FlatSystem(
        name=f"press{n}",
        states=states,
        inputs=[Signal(u[i], "-", f"valve {i + 1}", (0.0, 1.0), limits=(0.0, 1.0)) for i in range(n)],
        parameters=[Parameter(m, 2.0, "kg", positive=True), Parameter(A, 200.0, "N/bar", positive=True),
                    Parameter(Q, 40.0, "bar/s", positive=True), Parameter(lk, 8.0, "1/s", positive=True),
                    Parameter(k, 2e4, "N/m", positive=True), Parameter(kn, 2e7, "N/m^3", positive=True),
                    Parameter(c, 200.0, "N s/m", positive=True), Parameter(kc, 5e3, "N/m", positive=True)],
        dynamics=dyn,
        flat_output=q,
        output_names=[f"ram{i + 1}" for i in range(n)],
    )


def press_model(n: int = 1, Np: int = 10) -> LoadedModel:
    refs = (0.02, 0.015)
    sc = Scenario(cost=CostWeights(Q={f"q{i + 1}": 1.0 for i in range(n)}, R=1e-18), Ts=0.002, Np=Np, duration=0.5,
                  x0={f"{s}{i + 1}": 0.0 for i in range(n) for s in ("q", "w", "P")},
                  reference=Setpoint({f"ram{i + 1}": refs[i] for i in range(n)}))
    return LoadedModel(f"press{n}", __file__, press(n), sc, sys.modules[__name__])  # type: ignore[arg-type]


def chiller() -> FlatSystem:
    T, u, C, h, Ta, Q = (ca.SX.sym(s) for s in ("T", "u", "C", "h", "Ta", "Q"))
    return FlatSystem(
        name="chiller",
        states=[Signal(T, "K", "bath temperature", (270.0, 300.0))],
        inputs=[Signal(u, "-", "coolant valve", (0.0, 1.0), limits=(0.0, 1.0))],
        parameters=[Parameter(C, 1000.0, "J/K", positive=True), Parameter(h, 10.0, "W/K", positive=True),
                    Parameter(Ta, 295.0, "K"), Parameter(Q, 500.0, "W", positive=True)],
        dynamics=[(h * (Ta - T) - Q * ca.sqrt(u)) / C],
        flat_output=[T],
        output_names=["bath"],
    )


def _guard(system: FlatSystem) -> InputGuard:
    maps = derive_flatness(system)
    lo = np.array([s.limits[0] for s in system.inputs])
    hi = np.array([s.limits[1] for s in system.inputs])
    return InputGuard(system, maps, lo, hi, "test")


def test_reach_follows_the_direction_of_each_input() -> None:
    """A cooling valve (v falls as u opens): more cooling than open gives -> open; warming -> closed."""
    g = _guard(chiller())
    x, d = np.array([290.0]), np.zeros(0)
    v_closed, v_open = 10.0 * 5.0 / 1000.0, (10.0 * 5.0 - 500.0) / 1000.0  # T' at u = 0 and at u = 1 [K/s]
    assert g.reach.beyond(x, np.array([v_open - 0.1]), d, None) == 1
    assert g.reach.u_sat[0] == 1.0 and g.reach.sat_mask == [True]
    assert "bath_d1 = -0.55 is beyond the 0.05 .. -0.45 that u gives" in g.reach.text(np.array([v_open - 0.1]))
    assert g.reach.beyond(x, np.array([v_closed + 1e-3]), d, None) == 1
    assert g.reach.u_sat[0] == 0.0
    assert g.reach.beyond(x, np.array([0.5 * (v_open + v_closed)]), d, None) == 0  # reachable
    assert g.reach.sat_mask == [False]
    assert g.reach.beyond(x, np.array([float("nan")]), d, None) == 0


def test_reach_decides_per_channel_on_a_mimo_press() -> None:
    """Two rams coupled by a spring: each channel's v against its own valve, the other valve held."""
    g = _guard(press(2))
    x, d = np.zeros(6), np.zeros(0)
    assert g.reach.beyond(x, np.array([20.0 * V_OPEN, 0.5 * V_OPEN]), d, np.array([0.0, 0.0])) == 1
    assert g.reach.sat_mask == [True, False] and g.reach.u_sat[0] == 1.0
    assert g.reach.beyond(x, np.array([2.0 * V_OPEN, -1.0]), d, None) == 2
    assert g.reach.sat_mask == [True, True] and g.reach.u_sat.tolist() == [1.0, 0.0]
    # at rest the coupling spring is slack: the other valve does not move v_i (the oracle Q sqrt(u) A / m)
    assert g.reach._fn.res["v_hi"].tolist() == pytest.approx([V_OPEN, V_OPEN], rel=1e-12)
    assert g.reach._fn.res["v_lo"].tolist() == pytest.approx([0.0, 0.0], abs=1e-9)


def _loop(model: LoadedModel, monkeypatch: pytest.MonkeyPatch | None = None) -> object:
    exp = Experiment.from_model(model)
    if monkeypatch is not None:  # the step before: no input is put on its limit where the map has no u
        monkeypatch.setattr(InputReach, "beyond", lambda self, *a: 0)
    return exp.run(exp.make_controller("mpc-df", engine="python"))


@pytest.mark.slow  # two closed loops of 250 steps each (16 s and 27 s at load 3 on 2 cores)
@pytest.mark.parametrize("n", [1, 2])
def test_a_cold_start_opens_the_valves_fully(n: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """The first plans ask beyond the inverse's reach: the valves open fully, no fallback law, no singular
    event at a closed valve; without the decision the same loop applies the LQR law's partial opening."""
    r = _loop(press_model(n))
    kinds = {e.kind for e in r.events}
    assert not kinds & {"nonfinite_u", "singular", "fallback"}, r.events[:3]
    assert r.u[0].tolist() == [1.0] * n
    first = r.events[0]
    assert first.step == 0 and first.kind == "clip" and "ram1_d3 = " in first.message
    assert f"is beyond the 0 .. {V_OPEN:g} that u1 gives over its limits 0 .. 1 here" in first.message
    assert np.max(np.abs(r.x[-1, ::3] - [0.02, 0.015][:n])) < 2e-4

    old = _loop(press_model(n), monkeypatch)
    assert sum(e.kind == "nonfinite_u" for e in old.events) >= 50  # of 250 steps (measured: 130 and 151)
    assert np.all(old.u[0] < 0.6)
    err = lambda res: float(np.sum(np.abs(res.x[:, ::3] - [0.02, 0.015][:n])))  # noqa: E731
    assert err(r) < 0.7 * err(old)  # measured: 0.54x (one ram), 0.49x (two)


def test_a_partly_reachable_mimo_request() -> None:
    """One ram asked beyond its valve, the other within: the first at its limit, the second the input map's
    own finite u (one clip event) or, where that is not finite either, the fallback law's."""
    exp = Experiment.from_model(press_model(2))
    c = exp.make_controller("mpc-df", engine="python")
    x, d = np.zeros(6), np.zeros(0)
    c.ws.v[:] = [20.0 * V_OPEN, 0.25 * V_OPEN]
    u = np.array([float("nan"), 0.0625])
    c._nonfinite_u(0.0, u, x, d)
    assert u.tolist() == [1.0, 0.0625]
    assert c.state.events[-1].kind == "clip" and "ram2_d3" not in c.state.events[-1].message
    u = np.array([float("nan"), float("nan")])
    c._nonfinite_u(0.0, u, x, d)
    ev = c.state.events[-1]
    assert ev.kind == "nonfinite_u" and "ram1_d3 = " in ev.message and "then the inputs asked beyond" in ev.message
    assert u[0] == 1.0 and math.isfinite(u[1])


def test_a_closed_valve_is_not_a_singular_decoupling() -> None:
    """|dv/du| = inf at u = 0 and a u below 0 by rounding: a vertical tangent (du/dv = 0), told apart."""
    g = _guard(press(1))
    x, d = np.array([0.01, 0.0, 1.0]), np.zeros(0)
    assert g.measure(x, np.zeros(1), d) == float("inf")
    for u in (0.0, -1e-20):  # singular for a v-parametrized NLP (derivatives not finite), not for an applied u
        assert g.singular(x, np.array([u]), d) and g.vertical_tangent()
    assert g.singular(x, np.array([-0.1]), d) and not g.vertical_tangent()  # outside sqrt's domain
    assert g.singular(np.array([float("nan"), 0.0, 1.0]), np.zeros(1), d) and not g.vertical_tangent()
    assert not g.singular(x, np.array([0.25]), d)


def test_the_input_maps_closed_valve_is_applied_without_a_singular_event() -> None:
    """input_map(x, flat_input(x, u = 0)) is 0 to rounding (either sign: Newton nears a root with an infinite
    slope only at bisection's rate); the guard judges it on the limit, regular, and clips it silently."""
    system = press(1)
    g = _guard(system)
    maps, p, d = g.maps, system.p_default, np.zeros(0)
    events: list = []
    for x in ([0.0228, 0.454, 0.3], [0.0122, 0.315, 4.9], [0.0, 0.0, 0.0], [0.01, 0.0, 1.0]):
        xv = np.array(x)
        u = np.array([float(maps.input_map(xv, float(maps.flat_input(xv, 0.0, [], p)), [], p))])
        assert abs(u[0]) < 1e-12, (x, u)
        assert not g.singular(xv, u, d) or g.vertical_tangent()
        g.clip(u, events, 0, 0.0)
        assert 0.0 <= u[0] < 1e-12
    assert not events


def test_evaluate_input_names_the_inverse_reach() -> None:
    """v asking 200 x the valve's range: the message gives the u it would be (oracle (v / V_OPEN)^2 at rest),
    not a singular decoupling; one input and two."""
    maps = derive_flatness(press(1))
    with pytest.raises(FlatnessDomainError) as ei:
        maps.evaluate_input(np.zeros(3), np.array([V_OPEN * math.sqrt(200.0)]))
    msg = str(ei.value)
    assert "the inverse found no u within 2^7 x the range (u1 in 0 .. 1) around it (u would be u1 = 200)" in msg
    assert "singular" not in msg
    with pytest.raises(FlatnessDomainError) as ei:  # below what a closed valve gives, and sqrt has no u < 0
        maps.evaluate_input(np.zeros(3), np.array([-1.0]))
    assert ("ram1_d3 = -1 lies outside the 0 .. 4000 that u1 gives over its range 0 .. 1 here, and no u1 outside "
            "the range gives it either") in str(ei.value)
    maps2 = derive_flatness(press(2))
    with pytest.raises(FlatnessDomainError) as ei:
        maps2.evaluate_input(np.zeros(6), np.array([V_OPEN * math.sqrt(300.0), 0.5 * V_OPEN]))
    assert "(u would be u1 = 300, u2 = 0.25)" in str(ei.value)


def test_a_finite_u_never_reaches_the_decision(monkeypatch: pytest.MonkeyPatch) -> None:
    """At the setpoint with the valve part open every step's u is finite: InputReach.beyond is never called."""
    model = press_model(1)
    x_eq = {"q1": 0.02, "w1": 0.0, "P1": (2e4 * 0.02 + 2e7 * 0.02**3) / 200.0}
    model = dataclasses.replace(model, scenario=dataclasses.replace(model.scenario, x0=x_eq, duration=0.3))

    def refuse(*_: object) -> int:
        raise AssertionError("InputReach.beyond called on a finite u")

    monkeypatch.setattr(InputReach, "beyond", refuse)
    exp = Experiment.from_model(model)
    r = exp.run(exp.make_controller("mpc-df", engine="python"))
    assert np.all(np.isfinite(r.u)) and not r.events


@pytest.mark.slow  # compiles the C step with rows and the export once (~40 s at load 3 on 2 cores)
@pytest.mark.compiled
def test_the_c_step_with_rows_and_the_export_put_the_valve_on_its_limit_as_the_python_step(tmp_path) -> None:
    """The C step with rows hands a non-finite u back to the Python guard, the exported C decides it itself
    (fallback.c.in): the same inputs to 1e-9 and the C's input fix (8: on the limit in v's direction, with 1: no
    u from the input map) on every step the Python events name. Over the 55 steps of the cold start and the
    valve's first closing: from step 57 on (x equal to 4e-16) the Python step runs 6 iterations along the plan
    and the C kernel 3 (their convergence test at its tolerance, no guard there), and the loops part."""
    from flatmpc.cgen.render_rows import rows_tolerance
    from flatmpc.export import compare_rows, compiler_or_reason, export_mpc_df, load_library

    if compiler_or_reason()[0] is None:
        pytest.skip("no C compiler")
    model = press_model(1, Np=5)
    exp = Experiment.from_model(dataclasses.replace(model, scenario=dataclasses.replace(model.scenario, duration=0.11)))
    cp, cc = exp.make_controller("mpc-df", engine="python"), exp.make_controller("mpc-df", engine="c")
    rp, rc = exp.run(cp), exp.run(cc)
    assert cc.engine == "c" and cc._engine.nonlinear
    assert rp.u[0].tolist() == [1.0] and sum(e.kind == "clip" for e in rc.events) >= 40
    assert [e.kind for e in rc.events] == [e.kind for e in rp.events]
    assert float(np.max(np.abs(rc.u - rp.u) / (1.0 + np.abs(rp.u)))) < 1e-9

    ce = exp.make_controller("mpc-df", engine="python", solver="daqp")
    res = export_mpc_df(ce, tmp_path / "press", experiment=exp)
    lib = load_library(res)
    cmp = compare_rows(lib, res.recording)
    lib.close()
    tol = float(rows_tolerance(res.data)[0])
    assert cmp.n_status_mismatches == 0 and cmp.max_rel_u <= tol and cmp.max_rel_plan <= tol, cmp.coverage()
    fix = np.zeros(res.recording.n_steps, dtype=int)
    for e in ce.state.events:
        if e.kind == "clip" and "the input map has no u" in e.message:
            fix[e.step] = 9
    assert np.array_equal(cmp.u_fix, fix) and int(np.sum(fix == 9)) >= 40, cmp.coverage()
