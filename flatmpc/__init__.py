"""flatmpc: flatness-based model predictive control.

Layers (one sub-package each, in dependency order)::

    system.py        symbolic system definition (FlatSystem)
    flatness/        automatic derivation of the flatness maps and the Brunovsky chain
    controllers/     MPC-DF, NMPC, DF-FF and the passive/skyhook/LQR baselines
    qp/              QP backends (ProxSuite direct, qpsolvers) behind one adapter interface
    roads/           disturbance profiles (paper road, bump, pothole, ISO 8608, CSV)
    simulation/      closed-loop simulation on the nonlinear plant
    metrics/         peak/RMS, ISO 2631 comfort, closed-loop cost
    bench/           timing harness
    cli/             the ``flatmpc`` command

Public names are imported lazily, so ``import flatmpc`` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY: dict[str, str] = {
    # system definition
    "FlatSystem": "flatmpc.system",
    "Signal": "flatmpc.system",
    "Parameter": "flatmpc.system",
    "Quantity": "flatmpc.system",
    "Scenario": "flatmpc.scenario",
    "CostWeights": "flatmpc.scenario",
    # flatness
    "derive_flatness": "flatmpc.flatness",
    "FlatnessMaps": "flatmpc.flatness",
    "analyze": "flatmpc.flatness",
    # models
    "load_model": "flatmpc.model_loader",
    "bundled_models": "flatmpc.model_loader",
    # experiments (a model's scenario resolved: road, initial state, Ts, input hold)
    "Experiment": "flatmpc.experiment",
    # controllers
    "make_controller": "flatmpc.controllers.registry",
    "controller_names": "flatmpc.controllers.registry",
    # errors
    "FlatMPCError": "flatmpc.errors",
    "NotFlatError": "flatmpc.errors",
    "DimensionError": "flatmpc.errors",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'flatmpc' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
