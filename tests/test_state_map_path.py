"""MPCDFOptions.state_map_path: which path MPC-DF runs a linear state map on.

The linear path sees the map through precomputed matrices; its actuator rows are the input map linearized
along the previous plan. The exact path re-linearizes along the plan with the iterations and the merit of
the nonlinear maps. "auto" keeps the linear path except for a linear map with a constant offset under
input limits whose input map is nonlinear in v. Checked on two tanks fed by an equal-percentage valve with a
constant side inflow (tests/models_rows/valve_tanks.py: s = 1 + ln(Q / Qmax) / ln(Rv), the valve binding both
ways): "auto" takes the exact path and ends at the 0.8 m setpoint, where the linear path (forced) loses it;
the heated room of wall_room.py (offset, heater limit, input map linear in v) stays on the linear path; the
option's errors.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.experiment import Experiment

HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def tanks() -> Experiment:
    return Experiment.from_model(str(HERE / "models_rows" / "valve_tanks.py"))


def _level_error(exp: Experiment, **opts: object) -> tuple[bool, float, float]:
    c = exp.make_controller("mpc-df", engine="python", **opts)
    r = exp.run(c)
    return c.linear, float(abs(r.x[-1, 1] - 0.8)), float(np.max(r.u))  # h2 at the end, 1000 s after the 0.8 m step


@pytest.mark.slow
def test_auto_takes_the_exact_path_for_a_bent_input_map_under_limits(tanks: Experiment) -> None:
    assert tanks.maps.state_map_kind == "linear" and np.any(tanks.maps.state_map_offset() != 0.0)
    linear, err, u_max = _level_error(tanks)
    assert not linear
    assert err < 0.05 and u_max <= 1.0  # 0.027 m measured (NMPC-IPOPT with decision="u": 0.02 m)


@pytest.mark.slow
def test_the_linear_path_forced_loses_the_setpoint(tanks: Experiment) -> None:
    linear, err, _ = _level_error(tanks, state_map_path="linear")
    assert linear and err > 0.2  # 0.61 m measured: the valve chatters between its limits


def test_a_map_linear_in_v_keeps_the_linear_path() -> None:
    room = Experiment.from_model(str(HERE / "models_rows" / "wall_room.py"))
    assert np.any(room.maps.state_map_offset() != 0.0)
    assert room.make_controller("mpc-df", engine="python").linear
    assert not room.make_controller("mpc-df", engine="python", state_map_path="exact").linear


def test_linear_on_a_nonlinear_map_says_so_and_unknown_values_are_listed() -> None:
    maglev = Experiment.from_model(str(HERE / "natural_models" / "maglev.py"))
    with pytest.raises(ConfigurationError, match="state_map_path='linear' needs a linear state map"):
        maglev.make_controller("mpc-df", engine="python", state_map_path="linear")
    with pytest.raises(UnknownOptionError, match="exact"):
        maglev.make_controller("mpc-df", engine="python", state_map_path="matrices")
