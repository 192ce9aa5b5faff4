"""References: setpoints and planned flat trajectories that every controller can track.

See :mod:`flatmpc.references.base` for the protocol (bind to the maps, fill z_ref / v_ref over
a horizon), :mod:`.setpoint` for constant and stepped setpoints, :mod:`.trajectory` for planned
motions between end points (:func:`plan_point_to_point`), :mod:`.optimal` for optimal plans under
limits (:func:`plan_optimal`), :mod:`.min_time` for the shortest plan (:func:`plan_minimum_time`),
:mod:`.waypoints` for sequences of points (:func:`plan_waypoints`).
"""

from flatmpc.references.base import BoundReference, FunctionReference, HorizonReader, Reference, check_reference
from flatmpc.references.feasibility import ReferenceInputError, check_reference_in_box, reference_limit_warnings
from flatmpc.references.min_time import plan_minimum_time, point_to_point_minimum_duration
from flatmpc.references.optimal import BindingLimit, PlanInfeasibleError, PlanReport, plan_optimal
from flatmpc.references.setpoint import BoundSetpoint, Setpoint
from flatmpc.references.trajectory import FlatTrajectory, LimitViolation, PlanEndedError, plan_point_to_point
from flatmpc.references.waypoints import plan_waypoints

__all__ = [
    "BindingLimit",
    "BoundReference",
    "BoundSetpoint",
    "FlatTrajectory",
    "FunctionReference",
    "HorizonReader",
    "LimitViolation",
    "PlanEndedError",
    "PlanInfeasibleError",
    "PlanReport",
    "Reference",
    "ReferenceInputError",
    "Setpoint",
    "check_reference",
    "check_reference_in_box",
    "plan_minimum_time",
    "plan_optimal",
    "plan_point_to_point",
    "plan_waypoints",
    "point_to_point_minimum_duration",
    "reference_limit_warnings",
]
