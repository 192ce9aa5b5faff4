"""MPC-DF's step with QP rows in C for a nonlinear state map (controllers/mpc_df/c_engine_nonlinear.py,
flatmpc/cgen/nonlinear_step.py).

``engine="auto"`` runs the iterated step along the plan (the chain's iterations, the plant's samples with
the merit's backtracking, the rows, DAQP) in C on a nonlinear state map with binding input limits; the
Python step stays the reference. Both are fed the same measured states (the Python step's own closed
loop, step by step): u and the plan equal to 1e-9 of their largest entry over the run, with the same
QP solves, re-discretizations and events, on three systems of our own (tests/natural_models/: the
magnetic levitation switched on at 1 mA, the CSTR with its coolant limit binding, the tanh-friction
motor under its soft speed limit).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled.codegen import find_compiler
from flatmpc.errors import ConfigurationError
from flatmpc.experiment import Experiment

NATURAL = Path(__file__).parent / "natural_models"

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")
pytestmark = pytest.mark.compiled  # the generated-C path (tests/conftest.py)


def _experiment(model: str, scenario: str | None, duration: float, Np: int,
                limits: dict | None = None) -> Experiment:
    exp = Experiment.from_model(str(NATURAL / f"{model}.py"), scenario=scenario, duration=duration, limits=limits)
    return replace(exp, scenario=replace(exp.scenario, Np=Np))


def _lockstep(exp: Experiment, prepare: object = None, **opts: object) -> tuple[object, object, dict]:
    """The Python step's closed loop, then both steps fed its inputs one by one (module docstring);
    ``prepare(cp, cc)`` is called on the two new controllers first."""
    cp = exp.make_controller("mpc-df", engine="python", **opts)
    cc = exp.make_controller("mpc-df", engine="c", **opts)
    if prepare is not None:
        prepare(cp, cc)
    inputs: list[tuple] = []

    class Recorder:
        def __getattr__(self, name: str) -> object:
            return getattr(cp, name)

        def reset(self) -> None:
            cp.reset()
            inputs.clear()

        def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
            inputs.append((t, x.copy(), dbar.copy(), preview.copy()))
            return cp.step(t, x, dbar, preview)

    exp.run(Recorder())
    cp.reset()
    cc.reset()
    out: dict[str, list] = {"u": [[], []], "plan": [[], []], "qp": [[], []]}
    for t, x, d, p in inputs:
        for j, c in enumerate((cp, cc)):
            n0 = c.n_qp
            out["u"][j].append(np.array(c.step(t, x, d, p)))
            out["plan"][j].append(np.array(c.ws.plan))
            out["qp"][j].append(c.n_qp - n0)
    U, P = np.array(out["u"]), np.array(out["plan"])
    return cp, cc, {"du": float(np.max(np.abs(U[1] - U[0])) / np.max(np.abs(U[0]))),
                    "dplan": float(np.max(np.abs(P[1] - P[0])) / np.max(np.abs(P[0]))),
                    "qp": out["qp"], "steps": len(inputs), "u_python": out["u"][0]}


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "duration", "Np", "limits"), [
    ("maglev", "coil_start", 0.2, 10, {"u": (0.0, 15.0)}),
    pytest.param("cstr", None, 40.0, 20, None, marks=pytest.mark.slow),  # its own compile at Np 20: 12-25 s
    pytest.param("tanh_motor", "speed_limit", 0.6, 10, {"u": (-1.2, 1.2), "w": (-8.0, 8.0)},
                 marks=pytest.mark.slow),  # its own compile: over 10 s
])
def test_the_c_step_equals_the_python_step(model: str, scenario: str | None, duration: float, Np: int,
                                           limits: dict | None) -> None:
    """Each system with its input limit binding (the coil at 15 V, the coolant at 285 K and 305 K, the motor at
    1.2 V), the motor also under its soft speed limit."""
    exp = _experiment(model, scenario, duration, Np, limits)
    cp, cc, r = _lockstep(exp)
    assert cc.engine == "c" and cc._engine.nonlinear and cp.engine == "python"
    assert r["du"] <= 1e-9 and r["dplan"] <= 1e-9, r
    assert r["qp"][0] == r["qp"][1] and sum(r["qp"][0]) > 1.5 * r["steps"]
    assert cc.n_hold_updates == cp.n_hold_updates > 0
    assert [(e.step, e.kind) for e in cc.events] == [(e.step, e.kind) for e in cp.events]
    assert cc.n_fallbacks == cp.n_fallbacks and cc.n_recoveries == cp.n_recoveries
    u, lo, hi = np.array([np.asarray(a) for a in r["u_python"]]), cp.u_min, cp.u_max
    assert np.sum(np.isclose(u, lo, rtol=0, atol=1e-9) | np.isclose(u, hi, rtol=0, atol=1e-9)) >= 3


@needs_cc
@pytest.mark.slow
@pytest.mark.parametrize(("model", "scenario", "duration", "limits"), [
    ("maglev", "coil_start", 0.3, {"u": (0.0, 15.0)}),
    ("cstr", None, 90.0, None),
    ("tanh_motor", "speed_limit", 1.0, {"u": (-1.2, 1.2), "w": (-8.0, 8.0)}),
])
def test_the_c_step_equals_the_python_step_over_whole_runs_at_np_20(model: str, scenario: str | None,
                                                                     duration: float, limits: dict | None) -> None:
    """The whole scenarios at Np = 20. The motor's iterations stop one solve apart on a few steps (an iteration
    that moves the plan by the QP's accuracy only, 1e-13 of its scale, settles on one side and not the other),
    so the solves are not compared here."""
    exp = _experiment(model, scenario, duration, 20, limits)
    cp, cc, r = _lockstep(exp)
    assert r["du"] <= 1e-9 and r["dplan"] <= 1e-9, r
    assert cc.n_hold_updates == cp.n_hold_updates and cc.n_fallbacks == cp.n_fallbacks == 0
    assert [(e.step, e.kind) for e in cc.events] == [(e.step, e.kind) for e in cp.events]


@needs_cc
@pytest.mark.slow  # two closed loops with a compile: 8-16 s
@pytest.mark.parametrize("opts", [{"linearization_iterations": 1}, {"chain_every_step": True}],
                         ids=["real-time-iteration", "chain-every-step"])
def test_the_c_step_equals_the_python_step_in_the_other_iteration_modes(opts: dict) -> None:
    """The real-time iteration (one QP per step once the plans continue) and the chain's iterations on every
    step: the maglev with its coil at 15 V, the same u, plans and QP solves in C as in Python; the real-time
    iteration solves about one QP per step, the chain on every step more (its iterations from a plan the maps have
    no state for solve none: 0 on the first steps at 1 mA, then one or more before the samples' own)."""
    exp = _experiment("maglev", "coil_start", 0.2, 10, {"u": (0.0, 15.0)})
    cp, cc, r = _lockstep(exp, **opts)
    assert cc.engine == "c" and cp.engine == "python"
    assert r["du"] <= 1e-9 and r["dplan"] <= 1e-9, r
    assert r["qp"][0] == r["qp"][1]
    per_step = sum(r["qp"][0]) / r["steps"]
    assert per_step < 1.3 if "linearization_iterations" in opts else per_step >= 1.5, per_step


@needs_cc
def test_squarings_beyond_the_generated_ones_run_in_c() -> None:
    """The generated exponentials' limit set below the norms the maglev's plans reach (a quarter of the constructed
    K's): every re-discretization calls them again at Ts / 2^j and squares j times, numpy in the Python step
    (HoldExponential._squared) and C in the C step; the same loop to 1e-9 and the same count of those calls."""
    exp = _experiment("maglev", "coil_start", 0.1, 10, {"u": (0.0, 15.0)})

    def below(cp: object, cc: object) -> None:
        he = cp.pred.hold_exp
        limit = 0.25 * float(np.max(he.norms(cp.pred.hold0.K)))
        he.limit = limit
        cc._engine.fields["hexp_c"][2] = limit

    cp, cc, r = _lockstep(exp, below)
    assert cp.pred.hold_exp.n_extra_squarings > 0 and cp.n_hold_updates > 0
    # the Python step ran the loop twice (its own closed loop, then the lockstep; reset keeps this counter)
    assert 2 * cc.pred.hold_exp.n_extra_squarings == cp.pred.hold_exp.n_extra_squarings
    assert cc.n_hold_updates == cp.n_hold_updates
    assert r["du"] <= 1e-9 and r["dplan"] <= 1e-9, r


@needs_cc
def test_a_reset_engine_reproduces_its_first_run() -> None:
    """engine='auto' takes the C step; a second run after reset() repeats the first; no input leaves its limits."""
    exp = _experiment("maglev", "coil_start", 0.1, 10, {"u": (0.0, 15.0)})
    c = exp.make_controller("mpc-df")
    assert c.engine == "c" and c._engine.nonlinear
    r = exp.run(c)
    r2 = exp.run(c)
    assert np.max(np.abs(r2.u - r.u)) <= 1e-12 * np.max(np.abs(r.u))
    assert np.all((r.u >= 0.0) & (r.u <= 15.0)) and c.n_fallbacks == 0
    assert c.last_qp is not None and c.last_qp.ok


@needs_cc
def test_a_failed_qp_takes_the_controllers_recovery() -> None:
    """A hard speed band the motor at rest cannot reach at once (3 <= w <= 4 rad/s): an infeasible QP, the
    all-soft recovery on the C step's rows, the same loop and events as the Python step's."""
    exp = _experiment("tanh_motor", "speed_limit", 0.3, 10)
    sc = exp.make_controller("mpc-df", engine="python").options.soft_constraints[0]
    hard = {"state_constraints": (replace(sc, lo=3.0, hi=4.0),), "soft_constraints": ()}
    cp, cc, r = _lockstep(exp, **hard)
    assert cc.n_recoveries == cp.n_recoveries > 0
    assert [(e.step, e.kind) for e in cc.events] == [(e.step, e.kind) for e in cp.events]
    assert r["du"] <= 1e-9, r


@needs_cc
def test_unsupported_configurations_say_why() -> None:
    """The state map linearized at the state only keeps the Python step with the reason; engine='c' refuses it."""
    exp = _experiment("maglev", "coil_start", 0.02, 10)
    c = exp.make_controller("mpc-df", linearization="state", hold_update_tol=None)
    assert c.engine == "python" and "linearization='state'" in c.engine_reason
    with pytest.raises(ConfigurationError, match="linearization='state'"):
        exp.make_controller("mpc-df", engine="c", linearization="state", hold_update_tol=None)
