"""Dynamic extension of a :class:`~flatmpc.system.FlatSystem`: inputs prolonged into states.

Call contract
-------------
``extend_system(system, extension) -> FlatSystem`` with ``extension`` mapping input names to
prolongation orders ``k >= 0``. An input ``u`` prolonged ``k`` times becomes the states
``u, u_dot, ..., u^(k-1)`` (appended after the original states, inputs in declaration order)
and its k-th derivative is the new input, in the input's place::

    k = 1: states += [u],                 input u       -> u_dot
    k = 2: states += [u, u_dot],          input u       -> u_ddot
    k = 3: states += [u, u_dot, u_ddot],  input u       -> u_dot3   (then u_dot4, ...)

The input's symbol is reused as the state's symbol, so the dynamics, the flat output and the
quantities of ``system`` stay valid expressions of the extended system. Units get ``/s^j``
(``N`` -> ``N/s``, ``N/s^2``), ranges (the sampling box) are the input's own for every
derivative (as the derivation does for a disturbance's derivatives), limits stay on the state
``u`` (a state's limit is a soft constraint) and the derivatives have none. Parameters,
disturbances, quantities and the flat output are kept. The derivative names avoid the
derivation's reserved ``<name>_d<k>`` suffix.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import casadi as ca

from flatmpc.errors import ConfigurationError, NameClashError, UnknownOptionError
from flatmpc.system import FlatSystem, Signal

__all__ = ["derivative_name", "extend_system"]


def derivative_name(name: str, order: int) -> str:
    """The name of the ``order``-th derivative of input ``name`` (``u_dot``, ``u_ddot``, ``u_dot3``)."""
    if order == 0:
        return name
    if order == 1:
        return f"{name}_dot"
    if order == 2:
        return f"{name}_ddot"
    return f"{name}_dot{order}"


_PER_S = re.compile(r"^(.*)/s(?:\^(\d+))?$")


def _unit(unit: str, order: int) -> str:
    """``unit`` per s^order (``N`` -> ``N/s^2``; ``m/s^2`` -> ``m/s^3``; no unit -> ``1/s``)."""
    if order == 0:
        return unit
    base, n = unit or "1", order
    m = _PER_S.match(unit)
    if m and m.group(1) and "/" not in m.group(1):
        base, n = m.group(1), order + int(m.group(2) or 1)
    return f"{base}/s" if n == 1 else f"{base}/s^{n}"


def _orders(system: FlatSystem, extension: Mapping[str, int]) -> dict[str, int]:
    if not isinstance(extension, Mapping):
        raise ConfigurationError(
            f"extend_system: expected a mapping of input name to prolongation order, received "
            f"{type(extension).__name__}. Give e.g. {{{system.input_names[0]!r}: 2}}."
        )
    orders: dict[str, int] = {}
    for name, k in extension.items():
        if name not in system.input_names:
            raise UnknownOptionError(
                "input to prolong", str(name), system.input_names, hint="a dynamic extension prolongs inputs."
            )
        integral = isinstance(k, int) or (isinstance(k, float) and k.is_integer())
        if isinstance(k, bool) or not integral or int(k) < 0:
            raise ConfigurationError(
                f"extend_system: the prolongation order of {name!r} must be an integer >= 0, received {k!r}. "
                "Give how many times to differentiate that input, e.g. 2."
            )
        orders[str(name)] = int(k)
    return orders


def extend_system(system: FlatSystem, extension: Mapping[str, int]) -> FlatSystem:
    """``system`` with the named inputs prolonged (module docstring).

    Parameters
    ----------
    system : FlatSystem
        The system to extend.
    extension : mapping of input name to int
        How many times each input is prolonged (inputs not named, or with 0, stay inputs).

    Returns
    -------
    FlatSystem
        The extended system (``system`` itself when nothing is prolonged), named
        ``<name>_ext``, with ``nx + sum(k)`` states and the same number of inputs.

    Raises
    ------
    UnknownOptionError
        A key is not an input of ``system``.
    ConfigurationError
        An order is not an integer >= 0.
    NameClashError
        A derivative's name (``u_dot``, ...) is already used by a symbol, output or quantity.
    """
    if not isinstance(system, FlatSystem):
        raise ConfigurationError(
            f"extend_system: expected a flatmpc.FlatSystem, received {type(system).__name__}."
        )
    orders = _orders(system, extension)
    if not any(orders.values()):
        return system
    used = set(
        system.state_names + system.input_names + system.disturbance_names + system.parameter_names
        + tuple(system.output_names) + system.quantity_names
    )
    new_states: list[Signal] = []
    new_dyn: list[ca.SX] = []
    new_inputs: list[Signal] = []
    for sig in system.inputs:
        k = orders.get(sig.name, 0)
        if k == 0:
            new_inputs.append(sig)
            continue
        chain = [sig.symbol]
        for j in range(1, k + 1):
            nm = derivative_name(sig.name, j)
            if nm in used:
                raise NameClashError(
                    f"extend_system: the derivative name {nm!r} of input {sig.name!r} is already used in "
                    f"{system.name!r}; rename that symbol (names {sig.name}_dot, {sig.name}_ddot, "
                    f"{sig.name}_dot3, ... are taken by the extension)."
                )
            used.add(nm)
            chain.append(ca.SX.sym(nm))
        what = sig.description or sig.name
        new_states.append(Signal(sig.symbol, sig.unit, sig.description, sig.range, sig.limits))
        for j in range(1, k):
            new_states.append(Signal(chain[j], _unit(sig.unit, j), f"derivative {j} of {what}", sig.range))
        new_dyn.extend(chain[1:])
        new_inputs.append(Signal(chain[k], _unit(sig.unit, k), f"derivative {k} of {what}", sig.range))
    ext = ", ".join(f"{n} x{k}" for n, k in orders.items() if k)
    return FlatSystem(
        name=f"{system.name}_ext",
        states=(*system.states, *new_states),
        inputs=new_inputs,
        dynamics=[*(system.f_expr[i] for i in range(system.nx)), *new_dyn],
        flat_output=[system.y_expr[i] for i in range(system.nu)],
        disturbances=system.disturbances,
        parameters=system.parameters,
        output_names=system.output_names,
        quantities=system.quantities,
        description=f"{system.description or system.name} (dynamic extension: {ext} prolonged)",
    )
