"""MPCDFOptions.state_map_path: which path MPC-DF runs a linear state map on.

The linear path sees the map through precomputed matrices; its actuator rows are the input map linearized
along the previous plan, or exact rows where the input map is monotone in one affine combination
(.monotone_rows). The exact path re-linearizes along the plan with the iterations and the merit of the
nonlinear maps. "auto" takes the linear path for every linear map. Two tanks fed by an equal-percentage
valve with a constant side inflow (tests/models_rows/valve_tanks.py: s = 1 + ln(Q / Qmax) / ln(Rv), the valve
binding both ways) end at their 0.8 m setpoint on both paths; a resistor heater started at V = 0, the singular
point of its input map (tests/models_rows/joule_block.py), reaches its setpoint only on the linear path (its
input reach puts the voltage on its limit; the exact path's law stays at rest). Both maps have an offset and
an input map nonlinear in v.
Also: the option's errors.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.experiment import Experiment

HERE = Path(__file__).parent


def _end(exp: Experiment, **opts: object) -> tuple[bool, np.ndarray, float]:
    c = exp.make_controller("mpc-df", engine="python", **opts)
    r = exp.run(c)
    return c.linear, r.x[-1], float(np.max(r.u))


@pytest.mark.slow
def test_the_valve_tanks_hold_their_setpoint_on_both_paths() -> None:
    tanks = Experiment.from_model(str(HERE / "models_rows" / "valve_tanks.py"))
    assert tanks.maps.state_map_kind == "linear" and np.any(tanks.maps.state_map_offset() != 0.0)
    linear, x, u_max = _end(tanks, state_map_path="exact")
    assert not linear and abs(x[1] - 0.8) < 0.05 and u_max <= 1.0  # 0.027 m (NMPC-IPOPT, decision="u": 0.02)
    linear, x, u_max = _end(tanks)  # auto: the linear path, its valve rows exact (.monotone_rows)
    assert linear and abs(x[1] - 0.8) < 0.03 and u_max <= 1.0  # 0.024 m (with tangent rows: 0.61 m)


def test_the_heater_leaves_its_singular_start_on_the_linear_path() -> None:
    block = Experiment.from_model(str(HERE / "models_rows" / "joule_block.py"))
    assert np.any(block.maps.state_map_offset() != 0.0)
    linear, x, u_max = _end(block)
    assert linear and abs(x[1] - 340.0) < 0.5 and u_max == 24.0  # at 340 K, as NMPC-IPOPT
    linear, x, _ = _end(block, state_map_path="exact")
    assert not linear and abs(x[1] - 290.0) < 0.5  # the exact path's law at V = 0 keeps it at rest


def test_the_room_runs_either_path_on_request() -> None:
    room = Experiment.from_model(str(HERE / "models_rows" / "wall_room.py"))
    assert room.make_controller("mpc-df", engine="python").linear
    assert not room.make_controller("mpc-df", engine="python", state_map_path="exact").linear


def test_linear_on_a_nonlinear_map_says_so_and_unknown_values_are_listed() -> None:
    maglev = Experiment.from_model(str(HERE / "natural_models" / "maglev.py"))
    with pytest.raises(ConfigurationError, match="state_map_path='linear' needs a linear state map"):
        maglev.make_controller("mpc-df", engine="python", state_map_path="linear")
    with pytest.raises(UnknownOptionError, match="exact"):
        maglev.make_controller("mpc-df", engine="python", state_map_path="matrices")
