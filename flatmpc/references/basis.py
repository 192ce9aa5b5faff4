"""Bases for a flat output over a plan's normalized time s in [0, 1]: polynomials and B-splines.

Call contract
-------------
::

    b = Basis.make("bspline", n=20, degree=3)       # or Basis.make("poly", n=8) (degree n - 1)
    M = b.matrix(s, j)                              # (len(s), n): d^j/ds^j of every basis function
    pieces = b.local_polys(c, breaks=True)          # [(s_a, s_b, coeffs low order first in sigma)]

``"poly"`` is the Bernstein basis of degree n - 1 (a polynomial; the convex-hull property keeps
the coefficients well scaled); ``"bspline"`` the clamped B-splines of the given degree on
uniformly spaced knots (n - degree - 1 interior knots), so y is C^(degree - 1). Both are
partitions of unity, and derivatives up to order j at s = 0 (s = 1) depend on the first (last)
j + 1 coefficients only. A flat output ``y(s) = M(s) @ c`` is a piecewise polynomial:
:meth:`Basis.local_polys` gives each piece's coefficients in the piece's normalized time
sigma = (s - s_a) / (s_b - s_a), which :mod:`flatmpc.references.trajectory` evaluates.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from flatmpc.errors import ConfigurationError, UnknownOptionError

__all__ = ["BASES", "Basis", "BasisKind"]

BasisKind = Literal["poly", "bspline"]
BASES = ("poly", "bspline")


@dataclass(frozen=True, eq=False)
class Basis:
    """A basis of n functions on [0, 1] (module docstring).

    Attributes
    ----------
    kind : {"poly", "bspline"}
    n : int
        Number of coefficients.
    degree : int
        Polynomial degree of each piece.
    knots : numpy.ndarray
        The full (clamped) knot vector, length n + degree + 1.
    """

    kind: str
    n: int
    degree: int
    knots: np.ndarray = field(repr=False)

    @classmethod
    def make(cls, kind: str, n: int, degree: int | None = None, *, min_n: int = 2, min_degree: int = 1) -> Basis:
        """The basis ``kind`` with ``n`` coefficients (``degree`` for B-splines; default ``min_degree``).

        Raises
        ------
        UnknownOptionError
            An unknown kind.
        ConfigurationError
            n < min_n (too few coefficients for the end conditions), or a degree below
            ``min_degree`` (y^(r) would not be continuous) or >= n.
        """
        if kind not in BASES:
            raise UnknownOptionError("plan basis", str(kind), BASES,
                                     hint="'poly': one polynomial over the motion; 'bspline': B-spline pieces.")
        if not (isinstance(n, (int, np.integer)) and not isinstance(n, bool)) or n < min_n:
            raise ConfigurationError(
                f"plan: n_coefficients must be an integer >= {min_n} (the end conditions fix {min_n} per flat "
                f"output), received {n!r}. Give more coefficients."
            )
        n = int(n)
        if kind == "poly":
            k = n - 1
            knots = np.concatenate([np.zeros(n), np.ones(n)])
        else:
            k = min_degree if degree is None else degree
            if not (isinstance(k, (int, np.integer)) and not isinstance(k, bool)) or not min_degree <= k < n:
                raise ConfigurationError(
                    f"plan: the B-spline degree must be an integer in [{min_degree}, {n - 1}] (at least the flat "
                    f"chain's order + 1, so that v is continuous, and below n_coefficients = {n}), received {k!r}."
                )
            k = int(k)
            interior = np.linspace(0.0, 1.0, n - k + 1)[1:-1]
            knots = np.concatenate([np.zeros(k + 1), interior, np.ones(k + 1)])
        return cls(kind, n, k, knots)

    @property
    def breaks(self) -> np.ndarray:
        """The pieces' boundaries in s, from 0 to 1."""
        return np.unique(self.knots)

    def matrix(self, s: np.ndarray, j: int = 0) -> np.ndarray:
        """(len(s), n): the j-th derivative in s of every basis function at s (right limits at knots)."""
        from scipy.interpolate import BSpline

        sp = BSpline(self.knots, np.eye(self.n), self.degree, extrapolate=False)
        if j:
            sp = sp.derivative(j) if j <= self.degree else None
        s = np.clip(np.asarray(s, dtype=float).reshape(-1), 0.0, 1.0)
        if sp is None:
            return np.zeros((s.size, self.n))
        out = np.asarray(sp(s), dtype=float).reshape(s.size, self.n)
        return np.nan_to_num(out)

    def local_polys(self, c: np.ndarray) -> list[tuple[float, float, np.ndarray]]:
        """Each piece of ``y(s) = M(s) @ c`` as (s_a, s_b, coefficients in sigma, low order first).

        The coefficients are the Taylor coefficients at s_a: ``y^(j)(s_a) h^j / j!`` with
        h = s_b - s_a, exact for a polynomial piece of this degree.
        """
        c = np.asarray(c, dtype=float).reshape(-1)
        br = self.breaks
        out = []
        for a, b in itertools.pairwise(br):
            h = b - a
            ders = [float((self.matrix(np.array([a]), j) @ c)[0]) for j in range(self.degree + 1)]
            # right-limit derivatives at s_a; the last piece's s_a is inside [0, 1)
            out.append((float(a), float(b), np.array([d * h**j / math.factorial(j) for j, d in enumerate(ders)])))
        return out

    def fit(self, s: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Least-squares coefficients (n,) of samples y(s) (an initial guess)."""
        return np.linalg.lstsq(self.matrix(s), np.asarray(y, dtype=float), rcond=None)[0]
