"""The passive baseline: u = 0 (clipped to the input limits), the plant's own spring and damper.

Call contract
-------------
``PassiveController(system, options=None)`` implements
:class:`~flatmpc.controllers.base.Controller`: ``step(t, x, dbar, preview)`` returns the zero
input of shape (nu,), clipped to ``options.u_limits`` where 0 lies outside them (a flow that may
not go below 0.05 kg/s stays at 0.05; status SATURATED, one ``"saturated"`` event at the first step),
always the same buffer. ``make_passive(system, maps, scenario,
**overrides)`` is its registry factory (``controller_options["passive"]``, then the overrides).
A reference is accepted and ignored (:meth:`~PassiveController.describe` says so).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.controllers.baselines.common import (
    ULimits,
    _Base,
    _check_limits,
    _limit_arrays,
    _scenario_u_limits,
    options_from,
)
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import check_reference
from flatmpc.scenario import Scenario
from flatmpc.system import FlatSystem


@dataclass(frozen=True)
class PassiveOptions:
    """The passive controller has no options (u = 0).

    Parameters
    ----------
    reference : Reference, optional
        Accepted so that every controller takes ``reference=``; ignored (see :meth:`describe`).
    u_limits : (float, float), sequence of (float, float), or None
        The inputs' limits [input units]: u = 0 is clipped to them (the factory gives the scenario's).
    """

    reference: Any = None
    u_limits: ULimits | None = None

    def __post_init__(self) -> None:
        check_reference(self.reference, "PassiveOptions.reference")
        object.__setattr__(self, "u_limits", _check_limits(self.u_limits, "PassiveOptions"))


class PassiveController(_Base):
    """u = 0: the plant's own spring and damper.

    Parameters
    ----------
    system : FlatSystem
        The controlled system.
    options : PassiveOptions, optional
    """

    name = "passive"

    def __init__(self, system: FlatSystem, options: PassiveOptions | None = None) -> None:
        super().__init__(system)
        self.options = options or PassiveOptions()
        self._u_held = np.zeros(system.nu)  # 0, or the nearest input inside the limits
        if self.options.u_limits is not None:
            lo, hi = _limit_arrays(self.options.u_limits, system.nu, "PassiveOptions")
            np.clip(self._u_held, lo, hi, out=self._u_held)
        self._clipped = bool(np.any(self._u_held != 0.0))
        self._said = False
        self._u[:] = self._u_held

    def reset(self) -> None:
        """No events; u back to 0 clipped to the limits."""
        super().reset()
        self._said = False
        self._u[:] = self._u_held

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """u = 0 clipped to the limits, shape (nu,) [input units] (the same every step)."""
        if self._clipped:
            self.last_status = StepStatus.SATURATED
            if not self._said:
                self._said = True
                self.events.append(ControllerEvent(0, float(t), "saturated", (
                    f"u = 0 lies outside the input limits: held at {self._u_held.tolist()} instead")))
        return self._u


def make_passive(
    system: FlatSystem, maps: FlatnessMaps | None, scenario: Scenario, **overrides: Any
) -> PassiveController:
    """Registry factory of :class:`PassiveController` (``controller_options["passive"]`` + overrides)."""
    opts = options_from(PassiveOptions, "passive",
                        {"reference": scenario.reference, **_scenario_u_limits(system, scenario, "passive")},
                        scenario.controller_options.get("passive", {}), overrides)
    return PassiveController(system, opts)
