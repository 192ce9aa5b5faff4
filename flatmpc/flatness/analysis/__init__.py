"""Is a system flat, and through which output: ``analyze(system) -> FlatnessAnalysis``.

Call contract
-------------
``analyze(system, *, output=None, box=None, n_samples=64, seed=0, rtol=1e-9,
normalization="max", derive_check=True) -> FlatnessAnalysis``

Modules (one test each)
-----------------------
``box``                the analysis box (``Signal.range`` and overrides), scrambled Sobol samples
``fields``             control-affine form, Lie brackets, rank tests in the box's scaled coordinates
``linearizability``    strong accessibility rank; involutivity of ``G_k = span{ad_f^j g_i, j < k}``
``linear``             controllability indices and the Brunovsky flat output of ``(A, B)``
``relative_degree``    a candidate output's relative degrees and decoupling matrix on the box
``candidate``          the candidate's verdict, its dynamic extension, the derivation's check
``expressions``        an output written as text in the user's names
``result``             :class:`FlatnessAnalysis`: fields, ``summary()``, ``to_dict()``

The disturbances are constants of the vector-field tests (sampled in the box, as the derivation
samples them); the parameters are at their defaults. A dynamic extension found is applied with
:func:`flatmpc.flatness.extension.extend_system`.
"""

from __future__ import annotations

from flatmpc.flatness.analysis.core import analyze
from flatmpc.flatness.analysis.result import FlatnessAnalysis

__all__ = ["FlatnessAnalysis", "analyze"]
