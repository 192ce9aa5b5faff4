"""The C step with rows for a nonlinear state map generates the input map's linearization along the plan
as a loop over the stages (flatmpc/cgen/nonlinear_step.py), not Np copies of the stage's code, when the
copies would exceed ``EXPAND_MAX_INSTRUCTIONS``.

System of this file: a diode-like heater element (P = V Is (exp(V / V0) - 1), a Newton input map) bonded to
a plate, with the ambient in kelvin (a linear state map with an offset, taken as nonlinear here for the
nonlinear kernel), under a voltage limit. Unrolled, its Np = 20 kernel was 6 MB of C and took 7 minutes of cc on a
loaded 2-core machine.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import casadi as ca
import pytest

import flatmpc.cgen.nonlinear_step as nonlinear_step
from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment
from flatmpc.model_loader import LoadedModel, load_model
from flatmpc.references import Setpoint
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.system import FlatSystem

pytestmark = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")


class _CapturedError(Exception):
    pass


def as_nonlinear(maps):
    """The same maps with the state map taken as nonlinear (the kernel of this file): the heater's state map is
    linear with an offset (the ambient in kelvin), which MPC-DF would run on its linear path."""
    return dataclasses.replace(maps, state_map_kind="affine", linear_state_map=None)


def _heater() -> FlatSystem:
    return load_model(str(Path(__file__).with_name("natural_models") / "diode_plate.py")).system


def _alpha_source_size(monkeypatch: pytest.MonkeyPatch, Np: int) -> int:
    captured = {}

    def record(functions: dict) -> str:
        captured.update(functions)
        raise _CapturedError

    monkeypatch.setattr(nonlinear_step, "casadi_source", record)
    scenario = Scenario(cost=CostWeights(Q={"Te": 0.01, "Tp": 1.0}, R=1e-2), Ts=2.0, Np=Np, duration=10.0,
                        x0={"Te": 340.0, "Tp": 330.0}, road="zero", reference=Setpoint({"plate": 350.0}))
    system = _heater()
    exp = Experiment.from_model(LoadedModel(system.name, Path(__file__), system, scenario, sys.modules[__name__]))
    exp = dataclasses.replace(exp, maps=as_nonlinear(exp.maps))
    with pytest.raises(_CapturedError):
        exp.make_controller("mpc-df", engine="c", fast_mode="compiled")
    cg = ca.CodeGenerator("alpha.c")
    cg.add(captured["flatmpc_rows_alpha"])
    return len(cg.dump())


def test_the_input_maps_linearization_is_generated_once_not_per_stage(monkeypatch):
    small, large = _alpha_source_size(monkeypatch, 5), _alpha_source_size(monkeypatch, 20)
    assert large < 1.2 * small, (small, large)   # unrolled: about 4x (20 stages against 5)
