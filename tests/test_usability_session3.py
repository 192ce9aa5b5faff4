"""Defects a new user found on systems of their own (third session), each with its regression test.

Own systems only (``tests/controller_systems.py``: ``skid``, two inputs with different limits).
"""

from __future__ import annotations

import controller_systems as cs
import numpy as np
import pytest

from flatmpc.controllers.mpc_df import MPCDFOptions
from flatmpc.errors import ConfigurationError, FlatMPCError
from flatmpc.experiment import Experiment
from flatmpc.metrics import tracking_metrics
from flatmpc.references import Setpoint

BASE = {"Ts": 0.02, "Np": 10, "Q": {"px": 1.0}, "R": 1e-2}


def test_stage_options_take_whole_floats_and_reject_what_they_cannot_mean():
    o = MPCDFOptions(**BASE, u_min=-1.0, u_max=1.0, input_limit_stages=3.0, input_hard_stages=2.0,
                     relinearize_iter=2.0)
    assert (o.input_limit_stages, o.input_hard_stages, o.relinearize_iter) == (3, 2, 2)
    assert all(isinstance(v, int) for v in (o.input_limit_stages, o.input_hard_stages, o.relinearize_iter))
    with pytest.raises(ConfigurationError, match=r"1\.\.Np = 10 or None.*received 50"):
        MPCDFOptions(**BASE, u_min=-1.0, u_max=1.0, input_limit_stages=50)  # was clamped silently
    with pytest.raises(ConfigurationError, match="exceeds input_limit_stages"):
        MPCDFOptions(**BASE, u_min=-1.0, u_max=1.0, input_limit_stages=2, input_hard_stages=5)
    with pytest.raises(ConfigurationError, match="no u_min/u_max"):
        MPCDFOptions(**BASE, input_limit_stages=3)  # was accepted with no rows to apply it to
    with pytest.raises(ConfigurationError, match=r"received 2\.5"):
        MPCDFOptions(**BASE, u_min=-1.0, u_max=1.0, input_limit_stages=2.5)


def test_a_setpoint_outside_the_box_is_refused_from_python_too(tmp_path):
    exp = Experiment.from_model(cs.model_file("skid", tmp_path), duration=0.2)
    with pytest.raises(FlatMPCError, match="outside the verification box"):
        exp.run("mpc-df", reference=Setpoint({"X": 5.0, "Y": 0.5}))  # px = 5 against the box [-2, 2]


def test_settling_ignores_a_step_scheduled_after_the_run(tmp_path):
    exp = Experiment.from_model(cs.model_file("skid", tmp_path), duration=0.6)
    ref = Setpoint({"X": [(0.0, 0.4), (5.0, 0.8)], "Y": 0.2})  # the second step lies after the run's end
    res = exp.run("mpc-df", reference=ref)
    m = {s.output: s for s in tracking_metrics(res, ref, exp.maps).outputs}
    x = m["X"]
    assert x.since == pytest.approx(0.0)  # measured from the last change inside the run
    settled = abs(x.final) <= x.band
    assert (x.settling_time < np.inf) == settled  # never "settled in 0 s" with the final error outside the band
    if not settled:
        assert x.settling_time == np.inf
