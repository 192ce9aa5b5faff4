"""A generated kernel's C state from Python: numpy views of its fields, and its ownership.

Call contract
-------------
A class holding a C object ``self._k`` made by ``<kernel>_new`` in ``self._lib`` derives from
:class:`OwnedKernel` and names its ``_FREE`` function: the object is freed with the Python object,
unless ``release()`` handed it to an owner (another kernel that frees it).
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

__all__ = ["OwnedKernel", "field_views"]


def field_views(field: Callable[..., Any], k: ctypes.c_void_p, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Writable views of the C state ``k``'s fields by name (module docstring)."""
    field.restype = ctypes.c_void_p
    n = ctypes.c_int()
    views: dict[str, np.ndarray] = {}
    for i, name in enumerate(names):
        addr = field(k, i, ctypes.byref(n))
        views[name] = np.frombuffer((ctypes.c_double * max(n.value, 1)).from_address(addr))[: n.value]
    return views


class OwnedKernel:
    """The ownership of a kernel's C object ``_k`` in ``_lib`` (module docstring)."""

    _FREE = ""
    """The name of the C function that frees ``_k`` (set by each subclass)."""
    _lib: ctypes.CDLL
    _k: ctypes.c_void_p | None

    def release(self) -> ctypes.c_void_p | None:
        """The C object, handed over to an owner that frees it (this object no longer does)."""
        k, self._k = getattr(self, "_k", None), None
        return k

    def __del__(self) -> None:
        k = getattr(self, "_k", None)
        if k is not None:
            getattr(self._lib, self._FREE)(k)
