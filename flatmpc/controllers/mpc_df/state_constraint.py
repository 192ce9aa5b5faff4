"""A linear limit on the predicted states of MPC-DF: :class:`StateConstraint` (``lo <= a' x <= hi``).

Validated in its constructor (bounds) and, against the model's state names, by :meth:`StateConstraint.vector`;
errors are :class:`~flatmpc.errors.ConfigurationError` or :class:`~flatmpc.errors.UnknownOptionError` listing
the valid names.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError

__all__ = ["StateConstraint"]


@dataclass(frozen=True)
class StateConstraint:
    """``lo <= a' x <= hi`` on every predicted state x(k+i), i = 1..Np.

    Parameters
    ----------
    coefficients : mapping of state name to float, or array of shape (nx,)
        The vector a [unit of the quantity / unit of each state].
    lo, hi : float
        Bounds in the unit of ``a' x`` (-inf / +inf allowed, not both).
    name : str
        Label used in messages (e.g. ``"suspension_travel"``).
    """

    coefficients: Mapping[str, float] | np.ndarray | Sequence[float]
    lo: float = -np.inf
    hi: float = np.inf
    name: str = "state_constraint"

    def __post_init__(self) -> None:
        lo, hi = float(self.lo), float(self.hi)
        if np.isnan(lo) or np.isnan(hi) or lo > hi or (np.isinf(lo) and np.isinf(hi)):
            raise ConfigurationError(
                f"StateConstraint {self.name!r}: need lo <= hi with at least one finite, received ({lo}, {hi})."
            )
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        if isinstance(self.coefficients, Mapping):
            object.__setattr__(self, "coefficients", dict(self.coefficients))

    def vector(self, state_names: Sequence[str]) -> np.ndarray:
        """a as an array of shape (nx,) in the order of ``state_names``."""
        if isinstance(self.coefficients, Mapping):
            a = np.zeros(len(state_names))
            for k, w in self.coefficients.items():
                if k not in state_names:
                    raise UnknownOptionError(f"state in StateConstraint {self.name!r}", k, list(state_names))
                a[list(state_names).index(k)] = float(w)
            return a
        a = np.asarray(self.coefficients, dtype=float).reshape(-1)
        if a.shape != (len(state_names),):
            raise DimensionError(
                f"StateConstraint {self.name!r}: expected {len(state_names)} coefficients, received {a.size}."
            )
        return a
