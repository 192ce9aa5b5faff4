"""Roads by name: ``make_road(name, **options)`` and ``road_names()``.

==========  ===================================================  ===================================
name        profile                                              options (keyword arguments)
==========  ===================================================  ===================================
paper       the paper's eqs. 16-17 (:class:`PaperRoad`)          none
bump        one (1 - cos) bump (:class:`Bump`)                   height, length, speed, start
pothole     one (1 - cos) pothole (:class:`Pothole`)             depth, length, speed, start
iso8608     ISO 8608 random road (:class:`ISO8608Road`),         road_class, speed, duration, seed,
            default class C, 20 m/s, seed 0                      n_waves, n_min, n_max, taper,
                                                                 waviness
zero        no road (:class:`ZeroDisturbance`)                   nd
csv         samples from a file (:meth:`CSVRoad.from_csv`)       path (required), smoothing
==========  ===================================================  ===================================

Names are case-insensitive. Two short forms, handy on the command line, put one option in the
name after a colon:

* ``"iso8608:C"`` (or ``"iso8608-C"``, the road's own ``name``) sets ``road_class="C"``;
* ``"csv:profile.csv"`` sets ``path="profile.csv"``.

So ``make_road(road.name)`` rebuilds an ISO 8608 road's class (with default speed and seed).
Unknown names and unknown options raise :class:`~flatmpc.errors.UnknownOptionError` listing
the valid ones.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.roads.base import Disturbance
from flatmpc.roads.bump import Bump, Pothole
from flatmpc.roads.csv_road import CSVRoad
from flatmpc.roads.iso8608 import ISO8608Road
from flatmpc.roads.paper import PaperRoad
from flatmpc.roads.zero import ZeroDisturbance

__all__ = ["make_road", "resolve_road", "road_names"]


@dataclass(frozen=True)
class _Entry:
    factory: Callable[..., Disturbance]
    options: tuple[str, ...]
    suffix_option: str | None
    required: tuple[str, ...] = ()


def _init_fields(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls) if f.init)


def _csv(path: str, smoothing: float | None = None) -> CSVRoad:
    return CSVRoad.from_csv(path, smoothing=smoothing)


_REGISTRY: dict[str, _Entry] = {
    "paper": _Entry(PaperRoad, (), None),
    "bump": _Entry(Bump, _init_fields(Bump), None),
    "pothole": _Entry(Pothole, _init_fields(Pothole), None),
    "iso8608": _Entry(ISO8608Road, _init_fields(ISO8608Road), "road_class"),
    "zero": _Entry(ZeroDisturbance, _init_fields(ZeroDisturbance), None),
    "csv": _Entry(_csv, ("path", "smoothing"), "path", required=("path",)),
}


def road_names() -> tuple[str, ...]:
    """Names accepted by :func:`make_road`."""
    return tuple(_REGISTRY)


def make_road(name: str, **options: Any) -> Disturbance:
    """Build a road profile by name.

    Parameters
    ----------
    name : str
        One of :func:`road_names` (case-insensitive), optionally with one option after a colon:
        ``"iso8608:C"`` (class) or ``"csv:path/to/file.csv"`` (path); see the module docstring.
    **options
        Keyword arguments of the road's class (units as in its docstring).

    Returns
    -------
    Disturbance

    Raises
    ------
    UnknownOptionError
        Unknown name or unknown option (the error lists the valid ones).
    ConfigurationError
        An option given twice (in the name and as keyword), a required option missing, or an
        invalid value.
    """
    if not isinstance(name, str):
        raise ConfigurationError(
            f"make_road: expected a road name (str), received {type(name).__name__}. Valid: {', '.join(_REGISTRY)}."
        )
    key, sep, suffix = name.partition(":")
    key = key.strip().lower()
    if not sep and key.startswith("iso8608-"):
        key, sep, suffix = "iso8608", ":", name.strip()[len("iso8608-"):]
    if key not in _REGISTRY:
        raise UnknownOptionError("road", name, road_names(), "Or build a Disturbance object yourself.")
    entry = _REGISTRY[key]
    for k in options:
        if k not in entry.options:
            raise UnknownOptionError(
                f"option of road {key!r}", k, entry.options,
                "This road takes no options." if not entry.options else "",
            )
    if sep:
        if entry.suffix_option is None:
            raise ConfigurationError(
                f"make_road: road {key!r} takes no ':' suffix, received {name!r}. Use {key!r} and keyword options."
            )
        if entry.suffix_option in options:
            raise ConfigurationError(
                f"make_road: {entry.suffix_option} given twice, in the name {name!r} and as a keyword "
                f"({options[entry.suffix_option]!r}). Give it once."
            )
        options = {**options, entry.suffix_option: suffix.strip()}
    missing = [k for k in entry.required if k not in options]
    if missing:
        raise ConfigurationError(
            f"make_road: road {key!r} needs {', '.join(missing)}; e.g. make_road('csv', path='road.csv') "
            "or make_road('csv:road.csv')."
        )
    return entry.factory(**options)


def resolve_road(road: str | Disturbance | None, nd: int) -> Disturbance:
    """A disturbance for a system with ``nd`` disturbance channels.

    ``None`` and ``"zero"`` give :class:`ZeroDisturbance(nd) <ZeroDisturbance>`, a string goes through
    :func:`make_road`, a :class:`Disturbance` is returned as is. The result's ``nd`` is checked.

    Raises
    ------
    DimensionError
        The road has another number of channels than the system.
    ConfigurationError
        ``road`` is neither None, a name nor a Disturbance.
    """
    if road is None:
        return ZeroDisturbance(nd)
    if isinstance(road, str):
        if road.strip().lower() == "zero":
            return ZeroDisturbance(nd)
        d = make_road(road)
    elif isinstance(road, Disturbance):
        d = road
    else:
        raise ConfigurationError(
            f"road: expected None, a road name or a Disturbance, received {type(road).__name__}. "
            f"Valid names: {', '.join(_REGISTRY)}."
        )
    if d.nd != nd:
        err = DimensionError(
            f"road {d.name!r} has {d.nd} channel(s) but the system has {nd} disturbance(s). "
            + ("Use road=None (or 'zero') for a system without disturbances." if nd == 0 else
               "Give a disturbance with one channel per system disturbance (a two-axle vehicle: "
               "flatmpc.roads.AxleRoad(road, wheelbase=...) in its scenario, whose wheelbase a named --road then "
               "takes).")
        )
        if isinstance(road, str):  # a road name given on the command line: a usage error (exit 2)
            err.usage_error = True  # type: ignore[attr-defined]
        raise err
    return d
