"""DF-FF: the flatness-based feedforward/feedback controller (Beltran-Carbajal et al. 2011).

The paper's comparison controller. On the Brunovsky chain of each flat output y_i (relative
degree r_i, flat coordinates ``z_i = (y_i, y_i', ..., y_i^(r_i - 1))``) it imposes

    v_i = y_i,ref^(r_i) - sum_j k_ij (z_ij - z_ij,ref),        j = 0 .. r_i - 1

with ``s^r_i + k_i,r_i-1 s^(r_i - 1) + ... + k_i0`` having the requested poles, and applies
``u = input_map(x, v, dbar)``: the disturbance d and its derivatives enter both the flat
coordinates ``z = to_flat(x, dbar)`` and the input map (the feedforward). Generic over any
derived flat system, SISO or MIMO (one chain per output).

Call contract
-------------
``DFFFController(system, maps, options)`` implements :class:`~flatmpc.controllers.base.Controller`
with ``n_preview = 0`` and ``n_dbar_orders = maps.n_dbar_orders``. Per step a single CasADi
Function ``dfff_step(x, dbar, p, z_ref, v_ref) -> (u, v, z)`` is evaluated through a
:class:`~flatmpc.compiled.fast.FastFunction` (no CasADi objects are created per step).

=========  ========  =================================================================
symbol     shape     meaning
=========  ========  =================================================================
z_ref      (nx,)     reference of the flat coordinates, ordered as ``maps.z_names``
v_ref      (nu,)     y_ref^(r): the feedforward of the reference, ordered as ``maps.v_names``
K          (nu, nx)  block-diagonal gain: v = v_ref - K (z - z_ref)
=========  ========  =================================================================

``reference`` is a :mod:`flatmpc.references` object (``Setpoint``, ``FlatTrajectory``), bound to
the maps in the constructor: v_ref is the feedforward of the planned motion and ``-K (z - z_ref)``
the feedback on the error; the reference is read at t into the step function's z_ref / v_ref
inputs in place (once, at construction, for a constant setpoint).
With ``reference=None`` (default) the flat outputs are regulated to zero (z_ref = 0, v_ref = 0).
For the quarter car (y = L = ms zs + mu zu) this means L -> 0 and L'' = kt (zr - zu) -> 0:
the wheel follows the road and the chassis moves as ``-(mu/ms) zr``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction, FastMode
from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.controllers.baselines import options_from
from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError, reraise_interrupt
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import BoundReference, HorizonReader, check_reference
from flatmpc.scenario import Scenario
from flatmpc.system import FlatSystem

__all__ = ["DFFFController", "DFFFOptions", "chain_gains", "make_dfff"]

SAMPLED_DESIGN = 0.3
"""The bandwidth Ts below which a continuous-time law applied every Ts behaves about as designed (2 pi / 0.3: about 21
samples per period); the sampling warning names it beside the stability bound, which alone still left a satellite
tumbling to 25 degrees under a saturated torque at 1.0 rad/s against its 1.35 rad/s bound (Ts = 0.5 s)."""

_FAST_MODES = ("auto", "buffer", "compiled")


@dataclass(frozen=True, eq=False)
class DFFFOptions:
    """Options of :class:`DFFFController`; give exactly one of ``poles`` and ``bandwidth``.

    Parameters
    ----------
    poles : sequence of complex, optional
        Closed-loop poles of the flat chains [rad/s], nx of them: the first r_1 for output 1,
        the next r_2 for output 2, ... Complex poles come in conjugate pairs within one
        output's group. Poles in the right half plane are accepted (for experiments; the loop
        then diverges).
    bandwidth : float, optional
        w > 0 [rad/s]: every chain gets the repeated real pole -w, i.e. the coefficients of
        ``(s + w)^r_i``.
    reference : Reference, optional
        What to track (:mod:`flatmpc.references`: ``Setpoint``, ``FlatTrajectory``), read at
        each step's t; None regulates the flat outputs to zero.
    fast_mode : {"auto", "buffer", "compiled"}
        Evaluation path of the per-step Function (see FastFunction).
    u_min, u_max : sequence of float, optional
        Input limits [unit(u)], one per input: u is saturated at them and each saturation is
        logged as a ``"saturated"`` event (status SATURATED). None: no saturation.

    Raises
    ------
    ConfigurationError
        Both or neither of ``poles`` and ``bandwidth``, a non-finite pole, ``bandwidth <= 0``, or
        a ``reference`` that is not a reference.
    """

    poles: Sequence[complex] | None = None
    bandwidth: float | None = None
    reference: Any = None
    fast_mode: FastMode = "auto"
    u_min: Sequence[float] | None = None
    u_max: Sequence[float] | None = None

    def __post_init__(self) -> None:
        if (self.u_min is None) != (self.u_max is None):
            raise ConfigurationError("DFFFOptions: give both u_min and u_max (use -inf/inf for a one-sided limit).")
        if self.u_min is not None:
            lo = tuple(float(v) for v in np.atleast_1d(self.u_min))
            hi = tuple(float(v) for v in np.atleast_1d(self.u_max))  # type: ignore[arg-type]
            if len(lo) != len(hi) or np.any(np.isnan(lo + hi)) or np.any(np.array(lo) >= np.array(hi)):
                raise ConfigurationError(f"DFFFOptions: need u_min < u_max per input, received {lo} and {hi}.")
            object.__setattr__(self, "u_min", lo)
            object.__setattr__(self, "u_max", hi)
        if (self.poles is None) == (self.bandwidth is None):
            raise ConfigurationError(
                "DFFFOptions: give exactly one of poles (one per flat coordinate) and bandwidth (a repeated "
                f"real pole -w [rad/s]); received poles={self.poles!r}, bandwidth={self.bandwidth!r}."
            )
        if self.bandwidth is not None:
            if not (isinstance(self.bandwidth, (int, float)) and np.isfinite(self.bandwidth) and self.bandwidth > 0):
                raise ConfigurationError(
                    f"DFFFOptions.bandwidth: expected a finite w > 0 [rad/s], received {self.bandwidth!r}."
                )
            object.__setattr__(self, "bandwidth", float(self.bandwidth))
        if self.poles is not None:
            try:
                poles = tuple(complex(pl) for pl in np.atleast_1d(np.asarray(self.poles, dtype=complex)))
            except (TypeError, ValueError):
                raise ConfigurationError(
                    f"DFFFOptions.poles: expected a sequence of numbers [rad/s], received {self.poles!r}."
                ) from None
            if not poles or not all(np.isfinite(pl) for pl in poles):
                raise ConfigurationError(f"DFFFOptions.poles: expected finite poles, received {self.poles!r}.")
            object.__setattr__(self, "poles", poles)
        check_reference(self.reference, "DFFFOptions.reference")
        if self.fast_mode not in _FAST_MODES:
            raise UnknownOptionError("FastFunction mode", str(self.fast_mode), _FAST_MODES)


def chain_gains(relative_degrees: Sequence[int], options: DFFFOptions) -> np.ndarray:
    """Block-diagonal gain K (nu, nx) placing the poles of every chain ``y_i^(r_i) = v_i``.

    Row i holds ``k_i0 .. k_i,r_i-1`` (the coefficients of the closed-loop polynomial below the
    leading 1) in the columns of output i's flat coordinates.

    Raises
    ------
    DimensionError
        ``options.poles`` does not have sum(r_i) entries.
    ConfigurationError
        The poles of one output are not closed under conjugation (the gains would be complex).
    """
    r = [int(ri) for ri in relative_degrees]
    nx, nu = sum(r), len(r)
    if options.poles is not None:
        poles = np.asarray(options.poles, dtype=complex)
        if poles.size != nx:
            raise DimensionError(
                f"DFFFOptions.poles: expected {nx} poles (relative degrees {tuple(r)}: r_i per output, in output "
                f"order), received {poles.size}."
            )
    K = np.zeros((nu, nx))
    off = 0
    for i, ri in enumerate(r):
        group = np.full(ri, -float(options.bandwidth)) if options.poles is None else poles[off : off + ri]
        c = np.poly(group)  # [1, a_{r-1}, ..., a_0]
        if np.max(np.abs(np.imag(c))) > 1e-9 * max(1.0, float(np.max(np.abs(c)))):
            raise ConfigurationError(
                f"DFFFOptions.poles: the poles of output {i} ({group.tolist()}) are not closed under complex "
                "conjugation, so the gains would be complex. Give each complex pole with its conjugate in the "
                "same output's group."
            )
        c = np.real(c)
        K[i, off : off + ri] = c[::-1][:ri]  # k_j multiplies y^(j), j = 0 .. r-1
        off += ri
    return K


class DFFFController:
    """Flatness-based feedforward/feedback control by pole placement on the flat chains.

    Parameters
    ----------
    system : FlatSystem
        The controlled system.
    maps : FlatnessMaps
        Its derived flatness maps (``derive_flatness(system)``).
    options : DFFFOptions
        Poles or bandwidth, optional reference.
    p : numpy.ndarray, optional
        Parameters the maps are evaluated with (default ``system.p_default``; the plant's
        parameters may differ, which models a parameter mismatch).

    Attributes
    ----------
    K : numpy.ndarray, shape (nu, nx)
        Chain gains (see :func:`chain_gains`).
    closed_loop_poles : numpy.ndarray
        Eigenvalues of A - B K of the Brunovsky pair [rad/s].
    step_function : casadi.Function
        ``dfff_step(x, dbar, p, z_ref, v_ref) -> (u, v, z)``.
    """

    name = "dfff"


    flat_input_hold: bool = True  # u is input_map(x, v, dbar): an inner loop may hold v
    def __init__(
        self, system: FlatSystem, maps: FlatnessMaps, options: DFFFOptions, p: np.ndarray | None = None
    ) -> None:
        if not isinstance(maps, FlatnessMaps):
            raise ConfigurationError(
                f"DFFFController: expected FlatnessMaps, received {type(maps).__name__}. "
                "Pass flatmpc.flatness.derive_flatness(system)."
            )
        if not isinstance(options, DFFFOptions):
            raise ConfigurationError(f"DFFFController: expected DFFFOptions, received {type(options).__name__}.")
        if (maps.system.nx, maps.system.nu, maps.system.nd) != (system.nx, system.nu, system.nd):
            raise ConfigurationError(
                f"DFFFController: the maps belong to {maps.system.name!r} (nx, nu, nd = {maps.system.nx}, "
                f"{maps.system.nu}, {maps.system.nd}), not to {system.name!r} ({system.nx}, {system.nu}, "
                f"{system.nd}). Derive the maps of the controlled system."
            )
        self.system, self.maps, self.options = system, maps, options
        nx, nu = system.nx, system.nu
        self.K = chain_gains(maps.relative_degrees, options)
        self.closed_loop_poles = np.linalg.eigvals(np.asarray(maps.A) - np.asarray(maps.B) @ self.K)
        self.step_function = self._build(system, maps, self.K)
        self._ff = FastFunction(self.step_function, mode=options.fast_mode)
        p_vec = system.p_default if p is None else np.asarray(p, dtype=float).reshape(-1)
        if p_vec.shape != (system.n_p,):
            raise DimensionError(f"DFFFController: p must have shape ({system.n_p},), received {np.shape(p)}.")
        self._ff.arg["p"][:] = p_vec
        self._arg_x, self._arg_dbar = self._ff.arg["x"], self._ff.arg["dbar"]
        self._arg_zref, self._arg_vref = self._ff.arg["z_ref"], self._ff.arg["v_ref"]
        self._u, self._v = self._ff.res["u"], self._ff.res["v"]
        self.reference: BoundReference | None = (
            options.reference.bind(maps) if options.reference is not None else None
        )
        self._ref: HorizonReader | None = None
        if self.reference is not None:  # writes z_ref(t), v_ref(t) straight into the step function's inputs
            self._ref = HorizonReader(self.reference, 1.0, np.zeros(1), Z=self._arg_zref.reshape(1, nx),
                                      V=self._arg_vref.reshape(1, nu))
        self._ref_live = self._ref is not None and not self._ref.constant
        self.n_preview = 0
        self.n_dbar_orders = int(maps.n_dbar_orders)
        self.last_v: np.ndarray | None = None
        self.last_status = StepStatus.OK
        self.events: list[ControllerEvent] = []
        from flatmpc.controllers.limits_support import InputGuard

        lo = None if options.u_min is None else np.broadcast_to(np.asarray(options.u_min), (nu,)).copy()
        hi = None if options.u_max is None else np.broadcast_to(np.asarray(options.u_max), (nu,)).copy()
        self._guard = InputGuard(system, maps, lo, hi, "dfff", p_vec)
        self._k = 0
        self._u_last: np.ndarray | None = None
        self._u_out = np.zeros(nu)

    @staticmethod
    def _build(system: FlatSystem, maps: FlatnessMaps, K: np.ndarray) -> ca.Function:
        nx, nu = system.nx, system.nu
        Kdm = ca.DM(K)
        for sym in (ca.SX, ca.MX):
            x = sym.sym("x", nx)
            dbar = sym.sym("dbar", maps.n_dbar)
            p = sym.sym("p", system.n_p)
            zref = sym.sym("z_ref", nx)
            vref = sym.sym("v_ref", nu)
            try:
                z = maps.to_flat(x, dbar, p)
                v = vref - ca.mtimes(Kdm, z - zref)
                u = maps.input_map(x, v, dbar, p)
            except (RuntimeError, NotImplementedError, TypeError) as exc:
                reraise_interrupt(exc)
                if sym is ca.MX:
                    raise
                continue
            return ca.Function(
                f"{system.name}_dfff_step", [x, dbar, p, zref, vref], [u, v, z],
                ["x", "dbar", "p", "z_ref", "v_ref"], ["u", "v", "z"],
            )
        raise AssertionError("unreachable")  # pragma: no cover

    @property
    def fast_mode(self) -> str:
        """Evaluation path of the per-step CasADi call in use: ``"compiled"`` or ``"buffer"``."""
        return str(self._ff.mode)

    def reset(self) -> None:
        """Forget the last step and the events (DF-FF is static feedback: no other state)."""
        self.last_v = None
        self.last_status = StepStatus.OK
        self.events = []
        self._k = 0
        self._u_last = None

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        """u = input_map(x, v_ref - K (to_flat(x, dbar) - z_ref), dbar), shape (nu,) [input units].

        ``last_v`` is set to the v of this step (a buffer overwritten by the next step).
        """
        self._arg_x[:] = x
        self._arg_dbar[:] = dbar
        if self._ref_live:
            self._ref.update(t)
        self._ff()
        self.last_v = self._v
        g = self._guard
        u = self._u_out
        u[:] = self._u
        status = StepStatus.OK
        finite = np.isfinite(u.sum())
        if not finite or (g._check is not None and g.singular(x, u, dbar) and not g.vertical_tangent()):
            if not self._at_reach(t, x, dbar, u, finite):
                g.event_singular(self.events, self._k, t, x)  # the input map is not defined here
                if not g.regular_side(x, self._v, dbar, u):  # the law's request just off the singular set,
                    u[:] = g.safe_input(self._u_last)        # else the last input
                status = StepStatus.FALLBACK
        if g.clip(u, self.events, self._k, t, kind="saturated") and status is StepStatus.OK:
            status = StepStatus.SATURATED
        self.last_status = status
        if self._u_last is None:
            self._u_last = u.copy()
        else:
            self._u_last[:] = u
        self._k += 1
        return u

    def _at_reach(self, t: float, x: np.ndarray, dbar: np.ndarray, u: np.ndarray, finite: bool) -> bool:
        """The inputs the law's v asks beyond what they give at their limits, on those limits in v's direction
        (``InputGuard.reach``; MPC-DF's decision): where the input map has no u (``finite`` False) and every
        other input is finite, or where the decoupling is singular and every input is asked beyond. A
        ``"clip"`` event naming the cause; True when it acted (``u`` set), else ``u`` untouched."""
        reach = self._guard.reach
        if reach is None:
            return False
        n = reach.beyond(x, self._v, dbar, self._u_last)
        if not n or (finite and n < u.size):
            return False
        why = "the input map has no u for the law's v" if not finite else "the decoupling matrix is singular here"
        text = reach.put_on_limits(u, self._v, why)
        if text is None:  # an input not asked beyond its limits has no finite u either
            return False
        self._guard.n_clipped += 1
        self.events.append(ControllerEvent(self._k, float(t), "clip", text))
        return True

    @property
    def z(self) -> np.ndarray:
        """Flat coordinates of the last step, shape (nx,) (a buffer overwritten by the next step)."""
        return self._ff.res["z"]

    def sample_time_warning(self, Ts: float) -> str | None:
        """A one-line warning when the poles are too fast for the sample time ``Ts`` [s], else None.

        The law is continuous-time; applied every Ts with its v held, the flat chain closes as
        ``z+ = (Ad - Bd K) z`` (``maps.brunovsky_discrete(Ts)``). Beyond spectral radius 1 that loop is
        unstable (bandwidth 20 rad/s at Ts = 10 s: 0/3500 W heater pulses at steady state, measured); the
        message gives the fastest scale of the poles for which it is stable (bisection on the radius).
        """
        Ad, Bd = self.maps.brunovsky_discrete(float(Ts))  # the chain over one sample, once for the bisection

        def radius(scale: float) -> float:
            opts = (dataclasses.replace(self.options, bandwidth=self.options.bandwidth * scale)
                    if self.options.poles is None else
                    dataclasses.replace(self.options, poles=tuple(np.asarray(self.options.poles) * scale)))
            K = chain_gains(self.maps.relative_degrees, opts)
            return float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K))))

        rho = radius(1.0)
        if rho < 1.0:
            return None
        lo, hi = 0.0, 1.0  # slow enough poles are stable: the radius tends to 1 from below as the scale -> 0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if radius(mid) < 1.0 else (lo, mid)
        now = float(np.max(np.abs(self.closed_loop_poles)))
        fastest = now * lo
        what = ("its bandwidth" if self.options.poles is None else "its fastest pole")
        edge = " (at the edge of stability)" if lo > 0.9 else ""
        return (f"{self.name}: {what} {now:.4g} rad/s is too fast for the sample time Ts = {float(Ts):g} s{edge}: "
                f"the law applied every Ts closes the flat chain with spectral radius {rho:.4g} (stable below 1), so "
                f"the loop chatters or diverges. It is stable below about {fastest:.4g} rad/s, and behaves as the "
                f"continuous design only well below that (bandwidth Ts <= {SAMPLED_DESIGN:g}: about "
                f"{SAMPLED_DESIGN / float(Ts):.3g} rad/s here); set the scenario's dfff_bandwidth, or DF-FF's option "
                "bandwidth.")

    def describe(self) -> str:
        """One line: the poles and what is tracked."""
        what = "the flat origin" if self.reference is None else repr(self.reference)
        poles = np.round(self.closed_loop_poles, 4).tolist()
        return (f"{self.name}: DF-FF on {self.system.name}, poles {poles} rad/s, "
                f"tracking {what} (feedforward v_ref, feedback -K (z - z_ref))")

    def __repr__(self) -> str:
        return f"DFFFController({self.system.name!r}, poles={np.round(self.closed_loop_poles, 6).tolist()})"


def make_dfff(system: FlatSystem, maps: FlatnessMaps | None, scenario: Scenario, **overrides: Any) -> DFFFController:
    """Registry factory of :class:`DFFFController`.

    The bandwidth is ``scenario.dfff_bandwidth`` unless ``controller_options["dfff"]`` or the
    overrides give ``poles`` or ``bandwidth``. Without maps they are derived here.
    """
    if maps is None:
        from flatmpc.flatness import derive_flatness

        maps = derive_flatness(system)
    layers = [dict(scenario.controller_options.get("dfff", {})), dict(overrides)]
    base: dict[str, Any] = {"reference": scenario.reference}
    limits = scenario.resolve_limits(system)
    if limits.has_input_limits:
        base.update(u_min=tuple(limits.u_lo), u_max=tuple(limits.u_hi))
    if not any(("poles" in lay) or ("bandwidth" in lay) for lay in layers):
        base["bandwidth"] = scenario.dfff_bandwidth
    elif any("poles" in lay and lay["poles"] is not None for lay in layers):
        for lay in layers:
            if "poles" not in lay:
                lay.pop("bandwidth", None)
    opts = options_from(DFFFOptions, "dfff", base, *layers)
    return DFFFController(system, maps, opts)
