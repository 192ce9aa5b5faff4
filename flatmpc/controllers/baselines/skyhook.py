"""The skyhook baseline: ``u_j = -c_sky * x_i``, a damper to an inertial frame (Karnopp).

Call contract
-------------
``SkyhookController(system, options)`` implements :class:`~flatmpc.controllers.base.Controller`:
``step(t, x, dbar, preview)`` returns u of shape (nu,) with ``u[input_name] = -c_sky *
x[velocity_state]`` and every other entry 0, clipped to ``options.u_limits`` (a ``"saturated"``
event and status SATURATED when clipped). ``make_skyhook(system, maps, scenario, **overrides)``
is its registry factory: the scenario's input limits, then ``controller_options["skyhook"]``
(which gives ``c_sky``), then the overrides. A reference is accepted and ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from flatmpc.controllers.baselines.common import (
    ULimits,
    _Base,
    _check_limits,
    _is_real,
    _limit_arrays,
    _scenario_u_limits,
    options_from,
)
from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import check_reference
from flatmpc.scenario import Scenario
from flatmpc.system import FlatSystem


@dataclass(frozen=True)
class SkyhookOptions:
    """Options of :class:`SkyhookController`.

    Parameters
    ----------
    c_sky : float
        Skyhook damping [input unit per velocity unit, N s/m for the quarter car], >= 0.
    velocity_state : str
        Name of the absolute velocity state the damper acts on (the quarter car's chassis
        velocity ``"vs"``).
    input_name : str or None
        Input that applies the force; None: the only input (required when nu > 1).
    u_limits : (float, float), sequence of (float, float), or None
        Clip u to [u_min, u_max] (status SATURATED when clipped), one pair for every input or one
        pair per input (in the system's input order); None: no clipping.
    reference : Reference, optional
        Accepted so that every controller takes ``reference=``; ignored (see :meth:`describe`).
    """

    c_sky: float
    velocity_state: str = "vs"
    input_name: str | None = None
    u_limits: ULimits | None = None
    reference: Any = None

    def __post_init__(self) -> None:
        check_reference(self.reference, "SkyhookOptions.reference")
        if not (_is_real(self.c_sky) and np.isfinite(self.c_sky) and self.c_sky >= 0):
            raise ConfigurationError(
                f"SkyhookOptions.c_sky: expected a finite damping >= 0 [N s/m], received {self.c_sky!r}."
            )
        object.__setattr__(self, "c_sky", float(self.c_sky))
        object.__setattr__(self, "u_limits", _check_limits(self.u_limits, "SkyhookOptions"))


class SkyhookController(_Base):
    """Ideal skyhook damping ``u = -c_sky * x_vel`` (Karnopp): a damper to an inertial frame.

    Parameters
    ----------
    system : FlatSystem
        The controlled system.
    options : SkyhookOptions
        Gain, velocity state and input.

    Raises
    ------
    UnknownOptionError
        ``velocity_state`` or ``input_name`` is not a state / input of the system.
    ConfigurationError
        The system has several inputs and ``input_name`` is not given.
    """

    name = "skyhook"

    def __init__(self, system: FlatSystem, options: SkyhookOptions) -> None:
        super().__init__(system)
        if not isinstance(options, SkyhookOptions):
            raise ConfigurationError(f"SkyhookController: expected SkyhookOptions, received {type(options).__name__}.")
        self.options = options
        _limit_arrays(options.u_limits, system.nu, "SkyhookOptions")  # checked here, not at the first step
        if options.velocity_state not in system.state_names:
            raise UnknownOptionError("velocity state for skyhook", options.velocity_state, system.state_names)
        self._iv = system.state_names.index(options.velocity_state)
        if options.input_name is None:
            if system.nu != 1:
                raise ConfigurationError(
                    f"SkyhookOptions.input_name: the system has {system.nu} inputs "
                    f"({', '.join(system.input_names)}); name the one that applies the skyhook force."
                )
            self._iu = 0
        else:
            if options.input_name not in system.input_names:
                raise UnknownOptionError("input for skyhook", options.input_name, system.input_names)
            self._iu = system.input_names.index(options.input_name)
        self._c = options.c_sky

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """u with ``u[input] = -c_sky * x[velocity_state]``, shape (nu,) [N for the quarter car]."""
        self._u[self._iu] = -self._c * x[self._iv]
        self._clip(self.options.u_limits, t)
        return self._u


def make_skyhook(
    system: FlatSystem, maps: FlatnessMaps | None, scenario: Scenario, **overrides: Any
) -> SkyhookController:
    """Registry factory of :class:`SkyhookController`.

    ``c_sky`` comes from ``scenario.controller_options["skyhook"]`` (2500 N s/m for the quarter
    car) unless overridden.

    Raises
    ------
    ConfigurationError
        Neither the scenario nor the overrides give ``c_sky``.
    """
    layers = ({"reference": scenario.reference, **_scenario_u_limits(system, scenario, "skyhook")},
              scenario.controller_options.get("skyhook", {}), overrides)
    if not any("c_sky" in layer for layer in layers):
        raise ConfigurationError(
            "make_skyhook: no skyhook gain; set scenario.controller_options['skyhook']['c_sky'] or pass "
            "c_sky=<N s/m>."
        )
    return SkyhookController(system, options_from(SkyhookOptions, "skyhook", *layers))
