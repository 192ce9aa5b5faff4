"""The planners take a resolved Limits object (``Experiment.limits``) as ``limits=``, and say what to pass otherwise;
the minimum-time docs name the report's fields as they are.

``plan_minimum_time(..., limits=exp.limits)`` raised a raw ``AttributeError: 'Limits' object has no
attribute 'items'`` from ``Limits.resolve``; the docs said ``report`` holds ``T_min``, a field it
does not have (the shortest duration is ``report.T``).
"""

from __future__ import annotations

import re

import casadi as ca
import pytest

from flatmpc import FlatSystem, Parameter, Signal
from flatmpc.errors import ConfigurationError
from flatmpc.flatness import derive_flatness
from flatmpc.limits import Limits
from flatmpc.references import PlanReport, min_time, plan_minimum_time, plan_optimal


def _lift() -> FlatSystem:
    """A hoist: load height h [m] and speed w [m/s], winch force u [N] against gravity and viscous loss."""
    h, w, u = (ca.SX.sym(n) for n in ("h", "w", "u"))
    m, g, c = (ca.SX.sym(n) for n in ("m", "g", "c"))
    return FlatSystem(
        name="hoist",
        states=[Signal(h, "m", "height", (-1.0, 12.0)), Signal(w, "m/s", "speed", (-3.0, 3.0))],
        inputs=[Signal(u, "N", "winch force", (0.0, 2000.0), limits=(0.0, 1500.0))],
        parameters=[Parameter(m, 100.0, "kg", positive=True), Parameter(g, 9.81, "m/s^2", positive=True),
                    Parameter(c, 20.0, "N s/m", positive=True)],
        dynamics=[w, (u - m * g - c * w) / m],
        flat_output=[h],
        output_names=["height"],
    )


@pytest.fixture(scope="module")
def maps():
    return derive_flatness(_lift())


def test_a_limits_object_plans_as_its_mapping(maps) -> None:
    lim = Limits.resolve(maps.system, {"w": (-1.0, 1.0)})
    by_object = plan_minimum_time(maps, {"height": 0.0}, {"height": 5.0}, limits=lim)
    by_mapping = plan_minimum_time(maps, {"height": 0.0}, {"height": 5.0}, limits=dict(lim.names))
    assert by_object.report is not None and by_mapping.report is not None
    assert by_object.report.T == pytest.approx(by_mapping.report.T, rel=1e-12)
    assert any(b.signal == "w" for b in by_object.report.binding)  # the object's speed limit was planned under
    assert by_object.check() == [] and by_object.check(lim) == []


def test_limits_resolve_takes_a_limits_object(maps) -> None:
    lim = Limits.resolve(maps.system, {"w": (-1.0, 1.0)})
    again = Limits.resolve(maps.system, lim, {"u": (0.0, 1400.0)})
    assert dict(again.names) == {"u": (0.0, 1400.0), "w": (-1.0, 1.0)}


@pytest.mark.parametrize("bad", [[(-1.0, 1.0)], "w=-1:1", 3.0])
def test_anything_else_is_refused_saying_what_to_pass(maps, bad: object) -> None:
    with pytest.raises(ConfigurationError, match=r"plan_optimal: limits must be a mapping \{name: \(lo, hi\)\} .* or a "
                       r"Limits object \(Experiment\.limits"):
        plan_optimal(maps, {"height": 0.0}, {"height": 5.0}, 10.0, limits=bad)  # type: ignore[arg-type]


def test_the_minimum_time_docs_name_the_report_fields() -> None:
    fields = set(PlanReport.__dataclass_fields__)
    docs = (min_time.__doc__ or "") + (plan_minimum_time.__doc__ or "")
    named = set(re.findall(r"\breport\.(\w+)", docs))
    assert {"T", "T_infeasible", "binding"} <= named, named
    assert named <= fields, named - fields
    assert "T_min" not in fields  # the shortest duration is report.T, as the docs say
