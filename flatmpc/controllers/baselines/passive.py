"""The passive baseline: u = 0, the plant's own spring and damper.

Call contract
-------------
``PassiveController(system, options=None)`` implements
:class:`~flatmpc.controllers.base.Controller`: ``step(t, x, dbar, preview)`` returns the zero
input of shape (nu,), always the same buffer. ``make_passive(system, maps, scenario,
**overrides)`` is its registry factory (``controller_options["passive"]``, then the overrides).
A reference is accepted and ignored (:meth:`~PassiveController.describe` says so).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from flatmpc.controllers.baselines.common import _Base, options_from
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
    """

    reference: Any = None

    def __post_init__(self) -> None:
        check_reference(self.reference, "PassiveOptions.reference")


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

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """u = 0, shape (nu,) [input units]."""
        return self._u


def make_passive(
    system: FlatSystem, maps: FlatnessMaps | None, scenario: Scenario, **overrides: Any
) -> PassiveController:
    """Registry factory of :class:`PassiveController` (``controller_options["passive"]`` + overrides)."""
    opts = options_from(PassiveOptions, "passive", {"reference": scenario.reference},
                        scenario.controller_options.get("passive", {}), overrides)
    return PassiveController(system, opts)
