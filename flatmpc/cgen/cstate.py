"""Numpy views of a generated kernel's C state, field by field.

Call contract
-------------
``fields = field_views(lib.<kernel>_field, k, names)``: ``<kernel>_field(k, id, &n)`` returns the
address of field ``id`` (the position of its name in ``names``, the order of the kernel's enum) and
its length n [doubles]; the result maps each name to a writable float64 view of length n (a field of
length 0 is an empty view). The views live as long as the kernel's state ``k``.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["field_views"]


def field_views(field: Callable[..., Any], k: ctypes.c_void_p, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Writable views of the C state ``k``'s fields by name (module docstring)."""
    field.restype = ctypes.c_void_p
    n = ctypes.c_int()
    views: dict[str, np.ndarray] = {}
    for i, name in enumerate(names):
        addr = field(k, i, ctypes.byref(n))
        views[name] = np.frombuffer((ctypes.c_double * max(n.value, 1)).from_address(addr))[: n.value]
    return views
