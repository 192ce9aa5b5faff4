"""Flat-vector plumbing of the NLP: a solver bound to numpy buffers and named block layouts.

Call contract: :class:`_BufferedSolver` (an ``nlpsol`` Function) exposes ``arg``/``res`` dicts of
1-D float arrays by the Function's input/output names and ``stats()`` of its own memory;
:class:`_Layout` ({name: (rows, cols)}) gives slices and column-major (rows, cols) views of a flat
vector (decision w, parameters, constraints g; scaled units as in the NLP).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import casadi as ca
import numpy as np


class _BufferedSolver:
    """An nlpsol Function bound to preallocated numpy buffers (CasADi's ``Function.buffer``).

    ``arg``/``res`` map the solver's input/output names (``x0``, ``p``, ``lbx``, ...; ``x``, ``f``,
    ``g``, ``lam_x``, ...) to 1-D float arrays (``arg`` given: share those input arrays); ``stats()``
    is the statistics of the buffer's own memory (``Function.stats()`` would read another one).
    """

    def __init__(self, f: ca.Function, arg: dict[str, np.ndarray] | None = None) -> None:
        self.arg: dict[str, np.ndarray] = {}
        self.res: dict[str, np.ndarray] = {}
        self._buf, self._eval = f.buffer()
        for i in range(f.n_in()):
            a = np.zeros(f.nnz_in(i)) if arg is None else arg[f.name_in(i)]  # shared inputs
            self.arg[f.name_in(i)] = a
            self._buf.set_arg(i, memoryview(a))
        for i in range(f.n_out()):
            r = np.zeros(f.nnz_out(i))
            self.res[f.name_out(i)] = r
            self._buf.set_res(i, memoryview(r))

    def __call__(self) -> None:
        self._eval()

    def stats(self) -> dict[str, Any]:
        """The solver statistics of the last call."""
        return dict(self._buf.stats())


class _Layout:
    """Named, column-major blocks of a flat vector: index slices built once."""

    def __init__(self, blocks: Mapping[str, tuple[int, int]]) -> None:
        self.blocks: dict[str, tuple[slice, tuple[int, int]]] = {}
        i = 0
        for name, (r, c) in blocks.items():
            self.blocks[name] = (slice(i, i + r * c), (r, c))
            i += r * c
        self.size = i

    def __contains__(self, name: str) -> bool:
        return name in self.blocks

    def __iter__(self):
        return iter(self.blocks)

    def __getitem__(self, name: str) -> slice:
        return self.blocks[name][0]

    def view(self, vec: np.ndarray, name: str) -> np.ndarray:
        """Block ``name`` of ``vec`` as an (r, c) view (column-major, as CasADi's vec)."""
        sl, shape = self.blocks[name]
        return vec[sl].reshape(shape, order="F")
