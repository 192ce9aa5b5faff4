"""Runs whose controller did not choose the applied input on many steps: a failure of the run.

Call contract
-------------
``replaced_input_warning(name, events, n_steps) -> str | None`` (:mod:`flatmpc.controllers.registry`, beside
``fallback_warning``, where a sweep's rows take it too): one line when more than
``FALLBACK_WARN_SHARE`` (10 %) of the ``n_steps`` control steps logged an event that replaced the
controller's own input (:data:`REPLACED_KINDS`: a singular decoupling matrix where the safe input was
applied, a non-finite input replaced by the last one), else None. ``simulate`` and ``compare`` exit 1
on it as on a run that fell back (:func:`flatmpc.controllers.registry.fallback_warning`): a
controller that never produced a finite input of its own has not run its closed loop.
"""

from __future__ import annotations

from flatmpc.controllers.registry import REPLACED_KINDS, replaced_input_warning

__all__ = ["REPLACED_KINDS", "replaced_input_warning"]
