"""Unknown input offsets and state loads added to a :class:`~flatmpc.system.FlatSystem` as disturbance channels.

Call contract
-------------
``with_disturbances(system, *, inputs=(), states=()) -> FlatSystem`` named ``<name>_dist``: the
original disturbances first, then one ``<input>_offset`` per named input (added to u wherever u
acts: dynamics, quantities, sensors), then one ``<state>_load`` per named state (added to that
state's derivative). The flat output, parameters and output names are unchanged.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import casadi as ca

from flatmpc.errors import ConfigurationError
from flatmpc.signals import Signal

if TYPE_CHECKING:
    from flatmpc.system import FlatSystem


def with_disturbances(
    system: FlatSystem,
    *,
    inputs: Sequence[str] | Mapping[str, tuple[float, float]] = (),
    states: Sequence[str] | Mapping[str, tuple[float, float]] = (),
) -> FlatSystem:
    """``system`` with unknown input or load disturbances added as new disturbance channels.

    For offset-free control on a model whose error has no disturbance channel of its own: the
    flatness maps of the returned system are derived with the new channels in dbar, an estimator
    (:mod:`flatmpc.estimation`, ``DisturbanceModel(kind="constant")``) estimates them, and every
    controller then cancels them through the maps it is built on.

    Parameters
    ----------
    system : FlatSystem
        The nominal system.
    inputs : sequence of input names, or mapping of input name to (low, high)
        For each, a disturbance ``<input>_offset`` [the input's unit] added to the input wherever
        it acts (the dynamics, the quantities and the sensors see ``u + offset``; the flat output
        does not depend on u). The range (for the maps' verification) defaults to the input's.
    states : sequence of state names, or mapping of state name to (low, high)
        For each, a disturbance ``<state>_load`` [state unit / s] added to that state's
        derivative (a generalized force divided by the inertia, a leak, a heat load). The range
        defaults to +-max |state range| per second.

    Returns
    -------
    FlatSystem
        Named ``<name>_dist``; the original disturbances first, then the input offsets in the
        order given, then the loads in the order given. Its disturbance profile needs the extra channels (zero for a
        plant without them: :class:`flatmpc.roads.ZeroDisturbance`, or ``pad_disturbance``).

    Raises
    ------
    UnknownOptionError
        A name is not an input / state of the system.
    ConfigurationError
        Nothing to add, or a name given twice.
    NameClashError
        A new channel's name (``<input>_offset``, ``<state>_load``) is already an identifier of the
        system (e.g. an output named ``T_load`` beside a load on ``T``).
    """
    from flatmpc.errors import UnknownOptionError
    from flatmpc.system import FlatSystem  # lazy: flatmpc.system imports this module

    def ranges(spec: Sequence[str] | Mapping[str, tuple[float, float]], valid: tuple[str, ...], kind: str,
               default: Mapping[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
        items = dict(spec) if isinstance(spec, Mapping) else {str(n): None for n in spec}
        if not isinstance(spec, Mapping) and len(items) != len(list(spec)):
            raise ConfigurationError(f"with_disturbances: {kind} {list(spec)} names one twice; give each once.")
        out = {}
        for n, r in items.items():
            if n not in valid:
                raise UnknownOptionError(f"{kind} of {system.name!r}", n, valid)
            out[n] = default[n] if r is None else (float(r[0]), float(r[1]))
        return out

    in_r = ranges(inputs, system.input_names, "input", {s.name: s.range for s in system.inputs})
    st_r = ranges(states, system.state_names, "state",
                  {s.name: (-max(map(abs, s.range)), max(map(abs, s.range))) for s in system.states})
    if not in_r and not st_r:
        raise ConfigurationError("with_disturbances: nothing to add; name inputs=[...] and/or states=[...].")
    _check_free_names(system, [*(f"{n}_offset" for n in in_r), *(f"{n}_load" for n in st_r)])
    # the new channels in the order given (inputs, then states), whatever the system's own order
    inp, st = {s.name: s for s in system.inputs}, {s.name: s for s in system.states}
    offset = {n: ca.SX.sym(f"{n}_offset") for n in in_r}
    load = {n: ca.SX.sym(f"{n}_load") for n in st_r}
    new: list[Signal] = [Signal(offset[n], inp[n].unit, f"unknown offset added to {n}", in_r[n], constant=True)
                         for n in in_r]
    new += [Signal(load[n], f"{st[n].unit}/s" if st[n].unit else "1/s", f"unknown load on d{n}/dt", st_r[n],
                   constant=True) for n in st_r]
    u_sub = ca.vertcat(*(system.u[i] + offset[s.name] if s.name in offset else system.u[i]
                         for i, s in enumerate(system.inputs)))
    f_expr = ca.substitute(system.f_expr, system.u, u_sub)
    rows = [f_expr[i] + load[s.name] if s.name in load else f_expr[i] for i, s in enumerate(system.states)]
    quants = [dataclasses.replace(q, expression=ca.substitute(q.expression, system.u, u_sub))
              for q in system.quantities]
    sensors = None
    if system.sensors is not None:
        sset = system.sensors
        sensors = dataclasses.replace(sset, sensors=tuple(
            dataclasses.replace(s, expression=None if s.expression is None else
                                ca.substitute(s.expression, system.u, u_sub)) for s in sset.sensors))
    return FlatSystem(
        name=f"{system.name}_dist",
        states=system.states,
        inputs=system.inputs,
        dynamics=rows,
        flat_output=[system.y_expr[i] for i in range(system.nu)],
        disturbances=(*system.disturbances, *new),
        parameters=system.parameters,
        output_names=system.output_names,
        quantities=quants,
        description=f"{system.description or system.name} (with unknown "
        + ", ".join([*(f"{n} offset" for n in in_r), *(f"{n} load" for n in st_r)]) + ")",
        sensors=sensors,
    )


def _check_free_names(system: FlatSystem, new_names: Sequence[str]) -> None:
    """Raise NameClashError when a channel ``with_disturbances`` would add is already a name of ``system``."""
    from flatmpc.errors import NameClashError

    used = {
        **{n: "parameter" for n in system.parameter_names},
        **{n: "quantity" for n in system.quantity_names},
        **{n: "flat output" for n in system.output_names},
        **{n: "disturbance" for n in system.disturbance_names},
        **{n: "input" for n in system.input_names},
        **{n: "state" for n in system.state_names},
    }
    for n in new_names:
        if n in used:
            kind = "offset on input" if n.endswith("_offset") else "load on state"
            base = n.rsplit("_", 1)[0]
            raise NameClashError(
                f"with_disturbances: the new disturbance channel {n!r} (the {kind} {base!r}) is already the "
                f"name of a {used[n]} of {system.name!r}; rename that {used[n]} in the model (the channels are "
                "always named <input>_offset and <state>_load)."
            )
