"""Classic baselines a suspension engineer compares against: passive, skyhook, LQR.

Call contract
-------------
Each class implements :class:`~flatmpc.controllers.base.Controller` (``step(t, x, dbar,
preview) -> u`` of shape (nu,), ``n_preview = 0``, ``n_dbar_orders = 1``, ``last_v = None``)
and takes a frozen options dataclass validated in its constructor. Factories
``make_passive``, ``make_skyhook``, ``make_lqr`` with the registry signature
``(system, maps, scenario, **overrides)`` read the scenario (``controller_options[name]``,
the cost weights) and let ``overrides`` replace options fields.

=================  ===========================================================================
controller         law
=================  ===========================================================================
passive            u = 0 (the plant's own spring and damper only)
skyhook            u_j = -c_sky * x_i, x_i an absolute velocity state (the quarter car's vs)
lqr                u = -K x, K the discrete-time LQR gain of the plant linearized at the origin
                   (x = 0, u = 0, d = 0) and discretized exactly (ZOH) with Ts; with a
                   reference, u = u_ref - K (x - x_ref) on the error, linearized at the
                   reference's (x_ref, u_ref) at t = 0
=================  ===========================================================================

References: every options class takes ``reference`` (:mod:`flatmpc.references`) so that one
``exp.run(name, reference=...)`` works for every controller. Passive and skyhook are not
tracking controllers: they ignore it and say so in :meth:`describe`. The LQR reads x_ref(t)
and u_ref(t) through the flatness maps at zero disturbance (it has no disturbance model).

Package layout
--------------
:mod:`~flatmpc.controllers.baselines.common` (``options_from``, the input limits, the shared
protocol base), :mod:`~flatmpc.controllers.baselines.passive`,
:mod:`~flatmpc.controllers.baselines.skyhook`, :mod:`~flatmpc.controllers.baselines.lqr` (each
with its options and factory) and :mod:`~flatmpc.controllers.baselines.linear` (``linearize``,
``discretize``).
"""

from flatmpc.controllers.baselines.common import ULimits as ULimits
from flatmpc.controllers.baselines.common import _Base as _Base
from flatmpc.controllers.baselines.common import _check_limits as _check_limits
from flatmpc.controllers.baselines.common import _is_real as _is_real
from flatmpc.controllers.baselines.common import _limit_arrays as _limit_arrays
from flatmpc.controllers.baselines.common import _scenario_u_limits as _scenario_u_limits
from flatmpc.controllers.baselines.common import options_from
from flatmpc.controllers.baselines.linear import discretize as discretize
from flatmpc.controllers.baselines.linear import dlqr as dlqr
from flatmpc.controllers.baselines.linear import linearize as linearize
from flatmpc.controllers.baselines.lqr import LQRController, LQROptions, make_lqr
from flatmpc.controllers.baselines.passive import PassiveController, PassiveOptions, make_passive
from flatmpc.controllers.baselines.skyhook import SkyhookController, SkyhookOptions, make_skyhook

__all__ = [
    "LQRController",
    "LQROptions",
    "PassiveController",
    "PassiveOptions",
    "SkyhookController",
    "SkyhookOptions",
    "make_lqr",
    "make_passive",
    "make_skyhook",
    "options_from",
]
