"""Automatic derivation of flatness maps.

``derive_flatness(system) -> FlatnessMaps``; the call contract of the maps (z, v, dbar and the
four CasADi Functions) is stated in :mod:`flatmpc.flatness.maps`, the method in
:mod:`flatmpc.flatness.derive` (stages: :mod:`.chain`, :mod:`.inverse`, :mod:`.verify`).
``analyze(system) -> FlatnessAnalysis`` (:mod:`flatmpc.flatness.analysis`): whether and through
which output a system is flat, and the dynamic extension (:mod:`.extension`) that makes a
candidate output's decoupling matrix invertible.
"""

from __future__ import annotations

from flatmpc.flatness.analysis import FlatnessAnalysis, analyze
from flatmpc.flatness.derive import derive_flatness
from flatmpc.flatness.maps import FlatnessMaps, MapKind, Verification

__all__ = ["FlatnessAnalysis", "FlatnessMaps", "MapKind", "Verification", "analyze", "derive_flatness"]
