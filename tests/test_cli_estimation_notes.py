"""What simulate and compare say about a run with an estimator: what its sensors do not observe (a note, even
while the estimate stays consistent), a lost and an inconsistent estimate together, the offset note that does not
send a run already under an estimator to one, the plant's parameters beside the model's, and the units of a
disturbance chain's derivatives."""

from __future__ import annotations

import contextlib
import io
import types

from flatmpc.cli import main
from flatmpc.cli._estimation import estimation_warnings, unobservable_note
from flatmpc.cli._limits import offset_note
from flatmpc.compare.result import _entry_unit
from flatmpc.estimation.metrics import EstimationMetrics
from flatmpc.model_loader import load_model

DIRS = [{"zs": 1.0, "zu": 1.0, "zr": 1.0}, {"vs": 1.0, "vu": 1.0, "zr_d1": 1.0}]


def _metrics(shares: dict[str, float]) -> EstimationMetrics:
    return EstimationMetrics(rms=dict.fromkeys(shares, 0.0), peak=dict.fromkeys(shares, 0.0), within_3sigma=shares,
                             within_3sigma_all=min(shares.values()), nees=1.0, step_median=0.0, step_p99=0.0,
                             step_max=0.0)


def test_what_the_sensors_miss_is_noted_once():
    assert unobservable_note([]) is None
    note = unobservable_note(DIRS)
    assert note is not None and "do not observe zs + zu + zr, vs + vu + zr_d1" in note
    assert unobservable_note(DIRS, "... the sensors do not observe zs + zu + zr (no ...") == (
        unobservable_note(DIRS[1:]))  # the warning named the first: the note the rest


def test_a_consistent_run_still_hears_of_what_it_cannot_see():
    system = load_model("quarter_car").system
    result = types.SimpleNamespace(estimate=None, metadata={"estimator_unobservable": DIRS[:1]})
    lines = estimation_warnings(result, _metrics({"zs": 0.99, "vs": 0.99, "zu": 0.99, "vu": 0.99}), system, "mpc-df")
    assert lines == [f"note: mpc-df: {unobservable_note(DIRS[:1])}"]


def test_the_offset_note_under_an_estimator_points_at_it():
    out = types.SimpleNamespace(output="angle", final=0.4, unit="rad", settling_time=float("inf"))
    tracking = types.SimpleNamespace(outputs=[out])
    system = types.SimpleNamespace(disturbance_names=("tau_l",))
    plain = offset_note(tracking, True, system)
    under = offset_note(tracking, True, system, estimated=True)
    assert plain is not None and "estimated with --estimator ekf" in plain
    assert under is not None and "--estimator ekf" not in under and "without --estimator" in under


def test_a_chains_derivative_has_its_units():
    units = {"zr": "m", "tau_l": "N m"}
    assert _entry_unit("zr", units) == "m"
    assert _entry_unit("zr_d1", units) == "m/s"
    assert _entry_unit("tau_l_d2", units) == "N m/s^2"
    assert _entry_unit("other_d1", units) == ""


def test_compare_names_the_plants_parameters_beside_the_models():
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["compare", "--scenario", "highway_bump", "--controllers", "passive", "--estimator", "ekf",
                   "--plant-param", "ms=260", "--duration", "0.05", "--no-plots"])
    assert rc == 0
    text = out.getvalue()
    assert "plant != model: ms = 260 kg (model 216.75)" in text
    assert "note: passive: the sensors do not observe zs + zu + zr" in err.getvalue()
