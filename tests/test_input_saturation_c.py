"""An input whose gain vanishes at its limit, in the C steps: the Python step, the C step and the exported C
decide the same input where the input map has no u (InputReach: the input on its limit in v's direction).

Own test system (not bundled): ``heater(zones)``, air zones heated from rest above ambient; zone 1 through a
heater element fed by a gas valve whose heat is ``P sqrt(u1)`` (u1 in [0, 1]; at u1 = 0, du/dv = 0 and the
input-limit rows linearized there do not bound v), zone 2 (``zones=2``) by an electric heater ``Q2 u2``
(u2 in [0, 1], a constant gain) and a wall to zone 1::

    Ce Te' = P sqrt(u1) - ke (Te - T1) - kr Te^2
    C1 T1' = ke (Te - T1) - k12 (T1 - T2) - ko T1
    C2 T2' = k12 (T1 - T2) - ko T2 + Q2 u2

Flat outputs T1 (relative degree 2) and T2 (1); the state map is linear (the C step with rows of a linear
state map, ``c_engine_rows``, and its export ``rows_controller.c.in``), the element's loss ``kr Te^2`` makes
the held input's feedback vary with the state (what that step is built for). Started cold (0 K above
ambient) toward 40 K (and 30 K): the first plans ask T1'' far beyond what a fully open valve gives at rest
(``P ke / (Ce C1)`` = 13.3 K/s^2) and beyond the inverse's reach, so the input map returns NaN; later plans ask
below what a closed valve gives (the valve shut), and the MIMO case gives u2 from the input map while u1 is
at its limit (one ``clip`` event naming u1 alone). The closed valve's u from the input map is 0 or a rounding
below it, where |dv/du| = inf (a vertical tangent): the guard judges it on the limit, regular, in Python and C.

Oracle: the Python step (``engine="python"``), the readable reference; the C step and the exported C equal it
to 1e-9 (the export's replay tolerance) and the C's input fix (``u_fix``) names what the Python events name.
Runtime (2 workers, load ~3): 25-40 s each (the C step's and the export's compiles, once per structure).
"""

from __future__ import annotations

import sys

import casadi as ca
import numpy as np
import pytest

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.controllers.input_guard import InputGuard
from flatmpc.experiment import Experiment
from flatmpc.model_loader import LoadedModel
from flatmpc.references import Setpoint

NONFINITE, SINGULAR, PLANT_LAW, REACH = 1, 2, 4, 8
"""The exported C's input-fix bits (``<TAG>_U_*``)."""


def heater(zones: int = 1) -> FlatSystem:
    Te, T1, T2, u1, u2 = (ca.SX.sym(s) for s in ("Te", "T1", "T2", "u1", "u2"))
    P, Ce, C1, C2, ke, k12, ko, kr, Q2 = (ca.SX.sym(s) for s in ("P", "Ce", "C1", "C2", "ke", "k12", "ko", "kr", "Q2"))
    states = [Signal(Te, "K", "heater element above ambient", (0.0, 400.0)),
              Signal(T1, "K", "zone 1 above ambient", (0.0, 120.0))]
    inputs = [Signal(u1, "-", "gas valve", (0.0, 1.0), limits=(0.0, 1.0))]
    wall = -k12 * (T1 - T2) if zones == 2 else 0
    dyn = [(P * ca.sqrt(u1) - ke * (Te - T1) - kr * Te**2) / Ce, (ke * (Te - T1) + wall - ko * T1) / C1]
    params = [Parameter(P, 4000.0, "W", positive=True), Parameter(Ce, 50.0, "J/K", positive=True),
              Parameter(C1, 300.0, "J/K", positive=True), Parameter(ke, 50.0, "W/K", positive=True),
              Parameter(ko, 10.0, "W/K", positive=True), Parameter(kr, 0.05, "W/K^2", positive=True)]
    flat = [T1]
    if zones == 2:
        states.append(Signal(T2, "K", "zone 2 above ambient", (0.0, 120.0)))
        inputs.append(Signal(u2, "-", "zone 2 electric heater", (0.0, 1.0), limits=(0.0, 1.0)))
        dyn.append((k12 * (T1 - T2) - ko * T2 + Q2 * u2) / C2)
        params += [Parameter(C2, 300.0, "J/K", positive=True), Parameter(k12, 20.0, "W/K", positive=True),
                   Parameter(Q2, 1500.0, "W", positive=True)]
        flat.append(T2)
    return FlatSystem(name=f"valve_heater{zones}", states=states, inputs=inputs, parameters=params, dynamics=dyn,
                      flat_output=flat, output_names=[f"zone{i + 1}" for i in range(zones)])


def heater_model(zones: int = 1) -> LoadedModel:
    names = ("Te", "T1", "T2")[: zones + 1]
    ref = {"zone1": 40.0, "zone2": 30.0} if zones == 2 else {"zone1": 40.0}
    sc = Scenario(cost=CostWeights(Q=dict.fromkeys(names[1:], 1.0), R=1e-5), Ts=0.05, Np=10, duration=10.0,
                  x0=dict.fromkeys(names, 0.0), reference=Setpoint(ref))
    return LoadedModel(f"valve_heater{zones}", __file__, heater(zones), sc, sys.modules[__name__])  # type: ignore[arg-type]


def _python_fix(events: list, n: int) -> np.ndarray:
    """Per step, the input fix the Python controller's events name (the exported C's ``u_fix`` bits)."""
    fix = np.zeros(n, dtype=int)
    for e in events:
        if e.kind == "clip" and "clipped to the limit in v's direction" in e.message:
            fix[e.step] |= REACH | (NONFINITE if "the input map has no u" in e.message else SINGULAR)
        elif e.kind == "nonfinite_u":
            fix[e.step] |= NONFINITE | (PLANT_LAW if "plant's LQR law" in e.message else 0)
            fix[e.step] |= REACH if "then the inputs asked beyond their limits" in e.message else 0
        elif e.kind == "singular":
            fix[e.step] |= SINGULAR
        elif e.kind == "fallback" and e.message.startswith("input map singular"):
            fix[e.step] |= PLANT_LAW
    return fix


@pytest.fixture
def vertical_tangents(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts the Python guard's vertical tangents (a closed valve's u judged regular) while the test runs."""
    seen = [0]
    orig = InputGuard.vertical_tangent

    def spy(self: InputGuard) -> bool:
        found = orig(self)
        seen[0] += found
        return found

    monkeypatch.setattr(InputGuard, "vertical_tangent", spy)
    return seen


@pytest.mark.slow
@pytest.mark.compiled
@pytest.mark.parametrize("zones", [1, 2])
def test_python_step_c_step_and_export_put_the_valve_on_its_limit_alike(zones, tmp_path, vertical_tangents):
    from flatmpc.cgen.render_rows import rows_tolerance
    from flatmpc.export import compare_rows, compiler_or_reason, export_mpc_df, load_library

    if compiler_or_reason()[0] is None:
        pytest.skip("no C compiler")
    exp = Experiment.from_model(heater_model(zones))
    cp = exp.make_controller("mpc-df", engine="python", solver="daqp")
    cc = exp.make_controller("mpc-df", engine="c", solver="daqp")
    assert cc.engine == "c" and cc._engine.rows and cp._guard.reach is not None
    rp, rc = exp.run(cp), exp.run(cc)
    reach = [e for e in rp.events if e.kind == "clip" and "clipped to the limit in v's direction" in e.message]
    assert len(reach) >= 80 and not {e.kind for e in rp.events} & {"nonfinite_u", "singular", "fallback"}
    assert rp.u[0, 0] == 1.0  # the cold start: the valve fully open
    assert sum("u = [0.0" in e.message.split("clipped")[-1] for e in reach) >= 10  # later shut: below closed
    if zones == 2:  # u1 on its limit, u2 the input map's own: the event names u1 alone
        assert any("u2 gives" not in e.message and 0.0 < rp.u[e.step, 1] < 1.0 for e in reach)
    else:  # the closed valve's u from the input map: a vertical tangent, regular (measured: 9 steps)
        assert vertical_tangents[0] >= 1
    assert [(e.step, e.kind) for e in rc.events] == [(e.step, e.kind) for e in rp.events]
    assert float(np.max(np.abs(rc.u - rp.u) / (1.0 + np.abs(rp.u)))) < 1e-9
    assert abs(float(rp.x[-1, 1]) - 40.0) < 1.0  # settling toward 40 K (measured 40.6 K, MIMO 40.0 K at 10 s)

    ce = exp.make_controller("mpc-df", engine="python", solver="daqp")
    res = export_mpc_df(ce, tmp_path / f"heater{zones}", experiment=exp)
    assert res.data.fallback["reach"] is not None and res.data.fallback["round"]
    lib = load_library(res)
    cmp = compare_rows(lib, res.recording)
    lib.close()
    tol = float(rows_tolerance(res.data)[0])
    n = res.recording.n_steps
    assert cmp.n_status_mismatches == 0 and cmp.max_rel_u <= tol and cmp.max_rel_plan <= tol, cmp.coverage()
    fix = _python_fix(ce.state.events, n)
    assert np.array_equal(cmp.u_fix, fix), (np.flatnonzero(cmp.u_fix != fix), cmp.coverage())
    assert int(np.sum(cmp.u_fix == NONFINITE | REACH)) >= 80, cmp.coverage()


def test_an_input_without_gain_over_its_limits_has_no_direction() -> None:
    """Where the valve's whole range moves zone 1's T1'' by no more than the gain tolerance times its width, the
    reach sets nothing (the singular law decides there), however far v asks; just below it, the valve opens."""
    from flatmpc.controllers.input_reach import InputReach
    from flatmpc.flatness import derive_flatness

    system = heater(1)
    maps = derive_flatness(system)
    x, d, v = np.array([20.0, 10.0]), np.zeros(0), np.array([1e4])
    span = 4000.0 * 50.0 / (50.0 * 300.0)  # T1'' fully open minus closed: P ke / (Ce C1) [K/s^2]
    for factor, n in ((0.99, 1), (1.01, 0)):
        reach = InputReach(system, maps, np.zeros(1), np.ones(1), system.p_default, gain_tol=factor * span)
        assert reach.beyond(x, v, d, None) == n and reach.sat_mask == [bool(n)]


def test_the_export_data_carry_the_reach() -> None:
    """The exported C's data are the Python guard's: the Function, the limits, the inputs held before a u and
    the gain tolerance (the decoupling's singular tolerance times the limits' width)."""
    from flatmpc.export.fallback import fallback_data

    exp = Experiment.from_model(heater_model(2))
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    fb = fallback_data(c)
    r = fb["reach"]
    assert fb["check"] == 2 and fb["round"] and fb["decoupling"] is not None
    assert r["u_lo"].tolist() == [0.0, 0.0] and r["u_hi"].tolist() == [1.0, 1.0] and r["u_rest"].tolist() == [0.5] * 2
    assert r["span_tol"].tolist() == [c._guard._tol] * 2
    v_lo, v_hi = (np.asarray(a).reshape(-1) for a in r["function"](np.zeros(3), np.full(2, 0.5), [], c.p))
    # at rest: T1'' = P ke sqrt(u1) / (Ce C1) (u2 held at 0.5 through the wall: k12 Q2 u2 / (C1 C2)), T2' = Q2 u2 / C2
    wall = 20.0 * 1500.0 * 0.5 / (300.0 * 300.0)
    assert v_lo.tolist() == pytest.approx([wall, 0.0], abs=1e-12)
    assert v_hi.tolist() == pytest.approx([4000.0 * 50.0 / (50.0 * 300.0) + wall, 5.0], rel=1e-12)


def test_the_box_only_c_step_never_carries_the_reach() -> None:
    """Without input limits as QP rows (the only controllers the box-only C step runs, c_engine_unsupported) the
    guard has no limits and no reach: its C fallback (a non-finite u: the last input, as the Python step then)
    has no such decision to make."""
    from flatmpc.controllers.mpc_df.c_engine import c_engine_unsupported

    exp = Experiment.from_model(heater_model(1))
    limited = exp.make_controller("mpc-df", engine="python", solver="daqp")
    free = exp.make_controller("mpc-df", engine="python", solver="boxqp", u_min=None, u_max=None)
    assert limited.force_limits and limited._guard.reach is not None
    assert "QP rows" in (c_engine_unsupported(limited) or "")
    assert not free.force_limits and free._guard.reach is None and not free._guard.active
    assert "QP rows" not in (c_engine_unsupported(free) or "")
