"""A candidate flat output: relative degrees, the decoupling matrix, the dynamic extension.

The chain is :func:`~flatmpc.flatness.analysis.relative_degree.candidate_chain` (the derivation's). The output is
a (static-feedback) flat output when ``sum(r_i) == nx`` and the decoupling matrix has rank nu at
every sample. When the decoupling matrix is singular at every sample, the dynamic extension is
searched for (the standard algorithm on the original inputs): the inputs whose columns are
nonzero, which appear first in the outputs' derivatives, are prolonged (each once per step) while
some other input's column is zero, until the decoupling matrix has full rank; at most nx
prolongations in all. When every input appears but the matrix stays singular, no prolongation of
the original inputs helps (a static feedback that recombines the inputs is needed first), and the
search says so.

Every verdict is checked with the derivation, ``derive_flatness`` on the system (or on
``extend_system(system, extension)``), and the derivation's answer is reported, with the point
of the decoupling matrix's singular set its verification found in the box
(``Verification.singular_point``, the point ``flatmpc derive`` names): an output invertible at
every sample but singular there is a flat output away from that set only, and says so.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from flatmpc.errors import FlatMPCError, NotFlatError, UnknownOptionError
from flatmpc.flatness.analysis.relative_degree import CandidateChain, candidate_chain
from flatmpc.flatness.extension import derivative_name, extend_system
from flatmpc.system import FlatSystem

__all__ = ["CandidateReport", "DerivationCheck", "ExtensionReport", "analyze_candidate", "derivation_check",
           "point_text"]


def point_text(point: Mapping[str, float]) -> str:
    """``name = value, ...`` with six significant digits (as ``flatmpc derive`` prints a singular point)."""
    return ", ".join(f"{k} = {v:.6g}" for k, v in point.items())


@dataclass(frozen=True)
class DerivationCheck:
    """What ``derive_flatness`` says about a system and its output.

    Attributes
    ----------
    derived : bool
        The maps were derived (no NotFlatError or other error).
    passed : bool
        Derived and its verification passed.
    relative_degrees : tuple of int
        The derivation's relative degrees (from the NotFlatError when it refused).
    message : str
        The verification's message, or the error's.
    singular_point : dict of str to float or None
        A point of the decoupling matrix's singular set inside the box, from the verification's
        search (``Verification.singular_point``; states, inputs, disturbances); None when it
        found none or the maps were not derived.
    """

    derived: bool
    passed: bool
    relative_degrees: tuple[int, ...]
    message: str
    singular_point: dict[str, float] | None = None

    def describe(self) -> str:
        """One line."""
        if self.passed:
            return f"derive_flatness derives and verifies it (relative degrees {self.relative_degrees})"
        if self.derived:
            return f"derive_flatness derives it but its verification fails: {self.message}"
        return f"derive_flatness refuses it: {self.message}"


def derivation_check(
    system: FlatSystem, box: Mapping[str, tuple[float, float]] | None, seed: int, cancel_tol: float
) -> DerivationCheck:
    """Run ``derive_flatness`` on ``system`` (its own verification sample count) and report its answer."""
    from flatmpc.flatness import derive_flatness

    try:
        try:
            maps = derive_flatness(system, box=box, seed=seed, cancel_tol=cancel_tol)
        except UnknownOptionError as exc:  # a derivative order in the box that this output does not use
            if not box or exc.kind != "signal in box":
                raise
            valid = set(exc.valid)
            maps = derive_flatness(system, box={k: v for k, v in box.items() if k in valid} or None, seed=seed,
                                   cancel_tol=cancel_tol)
    except NotFlatError as exc:
        return DerivationCheck(False, False, tuple(exc.relative_degrees), " ".join(str(exc).split()))
    except (FlatMPCError, RuntimeError) as exc:
        return DerivationCheck(False, False, (), f"{type(exc).__name__}: {' '.join(str(exc).split())}")
    v = maps.verification
    point = None if v.singular_point is None else {str(k): float(x) for k, x in v.singular_point.items()}
    return DerivationCheck(True, bool(v.passed), tuple(maps.relative_degrees), v.message or "verified", point)


@dataclass(frozen=True)
class ExtensionReport:
    """The dynamic extension that makes the decoupling matrix invertible.

    Attributes
    ----------
    extension : dict of str to int
        Input name -> prolongation order, for ``extend_system`` / ``derive_flatness(dynamic_extension=...)``
        (empty when none was found).
    found : bool
        The extended system's decoupling matrix has full rank.
    relative_degrees : tuple of int
        Of the extended system (the last step tried when not found).
    n_states : int
        States of the extended system (nx + sum of the orders).
    flat : bool
        Found, and ``sum(relative_degrees) == n_states``: a flat output of the extended system.
    steps : tuple of str
        What each step prolonged and why.
    message : str
        The verdict in one sentence.
    derivation : DerivationCheck or None
        ``derive_flatness(extend_system(system, extension))``, when found.
    """

    extension: dict[str, int]
    found: bool
    relative_degrees: tuple[int, ...]
    n_states: int
    flat: bool
    steps: tuple[str, ...]
    message: str
    derivation: DerivationCheck | None = None


@dataclass(frozen=True)
class CandidateReport:
    """A candidate output analysed on the box.

    Attributes
    ----------
    output_names : tuple of str
        The outputs' names.
    output_text : tuple of str
        Each output as CasADi prints it.
    relative_degrees : tuple of int
        Per output (-1: the input never appears within nx derivatives).
    n_states : int
        nx.
    decoupling_rank_min, decoupling_rank_max : int
        Numerical rank of ``dy^(r)/du`` over the samples.
    decoupling_margin_min : float
        Smallest ``s_min / s_max`` over the samples.
    singular_fraction : float
        Share of the samples where the decoupling matrix is singular.
    singular_point : dict of str to float or None
        The sample where it is closest to singular, when it is singular at some sample.
    singular_set_point : dict of str to float or None
        The point of the singular set ``derive_flatness``'s verification found in the box
        (:attr:`DerivationCheck.singular_point`), also when every sample misses it.
    zero_columns : tuple of str
        Inputs that do not appear in the highest derivatives.
    flat : bool
        ``sum(r) == nx`` and the decoupling matrix has full rank at every sample.
    message : str
        The verdict in one or two sentences.
    derivation : DerivationCheck or None
        ``derive_flatness`` on the system with this output.
    extension : ExtensionReport or None
        The dynamic extension, when the decoupling matrix is singular at every sample.
    """

    output_names: tuple[str, ...]
    output_text: tuple[str, ...]
    relative_degrees: tuple[int, ...]
    n_states: int
    decoupling_rank_min: int
    decoupling_rank_max: int
    decoupling_margin_min: float
    singular_fraction: float
    singular_point: dict[str, float] | None
    zero_columns: tuple[str, ...]
    flat: bool
    message: str
    derivation: DerivationCheck | None = None
    extension: ExtensionReport | None = field(default=None)
    singular_set_point: dict[str, float] | None = None

    @property
    def flat_away_from_singular_set(self) -> bool:
        """Flat at every sample, but the derivation found a singular point in the box."""
        return self.flat and self.singular_set_point is not None


def _find_extension(
    system: FlatSystem, first: CandidateChain, box: Mapping[str, tuple[float, float]] | None,
    n_samples: int, seed: int, rtol: float,
) -> ExtensionReport:
    ext: dict[str, int] = {}
    chain = first
    current = system
    steps: list[str] = []
    budget = system.nx
    while True:
        if any(r < 0 for r in chain.relative_degrees):
            msg = (f"output(s) {[n for n, r in zip(system.output_names, chain.relative_degrees, strict=True) if r < 0]}"
                   f" never depend on the inputs of the extended system: no dynamic extension of the inputs helps")
            return ExtensionReport(dict(ext), False, chain.relative_degrees, current.nx, False, tuple(steps), msg)
        if chain.rank_max == current.nu:
            break
        if not chain.zero_columns:
            msg = ("every input appears in the decoupling matrix but it stays singular: prolonging the original "
                   "inputs does not help (a static feedback that recombines the inputs is needed first)")
            return ExtensionReport(dict(ext), False, chain.relative_degrees, current.nx, False, tuple(steps), msg)
        present = [j for j, n in enumerate(current.input_names) if n not in chain.zero_columns]
        names = [system.input_names[j] for j in present]
        if sum(ext.values()) + len(names) > budget:
            msg = f"no extension within {budget} prolongations (nx) makes the decoupling matrix invertible"
            return ExtensionReport(dict(ext), False, chain.relative_degrees, current.nx, False, tuple(steps), msg)
        for nm in names:
            ext[nm] = ext.get(nm, 0) + 1
        steps.append(
            f"relative degrees {chain.relative_degrees}: {', '.join(current.input_names[j] for j in present)} "
            f"appear(s) first, {', '.join(chain.zero_columns)} not: prolong {', '.join(names)}"
        )
        current = extend_system(system, ext)
        chain = candidate_chain(current, box, n_samples=n_samples, seed=seed, rtol=rtol)
    rel = chain.relative_degrees
    flat = sum(rel) == current.nx
    shown = ", ".join(f"{n} {'once' if k == 1 else f'{k} times'}" for n, k in ext.items())
    new_inputs = ", ".join(derivative_name(n, k) for n, k in ext.items())
    if flat:
        msg = (f"prolonging {shown} (new input(s) {new_inputs}) makes the decoupling matrix invertible with "
               f"relative degrees {rel}, sum {sum(rel)} == {current.nx} states of the extended system: the output is "
               "flat through this dynamic extension")
    else:
        msg = (f"prolonging {shown} makes the decoupling matrix invertible with relative degrees {rel}, but their sum "
               f"{sum(rel)} < {current.nx} states of the extended system: not a flat output of the extension either")
    return ExtensionReport(dict(ext), True, rel, current.nx, flat, tuple(steps), msg)


def analyze_candidate(
    system: FlatSystem,
    box: Mapping[str, tuple[float, float]] | None = None,
    *,
    n_samples: int = 64,
    seed: int = 0,
    rtol: float = 1e-9,
    derive_check: bool = True,
) -> CandidateReport:
    """Relative degrees, decoupling matrix and (when it is singular everywhere) dynamic extension of
    ``system``'s flat output (module docstring)."""
    chain = candidate_chain(system, box, n_samples=n_samples, seed=seed, rtol=rtol)
    rel = chain.relative_degrees
    nx, nu = system.nx, system.nu
    names = tuple(system.output_names)
    text = tuple(str(system.y_expr[i]) for i in range(nu))
    full = chain.rank_min == nu
    flat = all(r > 0 for r in rel) and sum(rel) == nx and full
    missing = [n for n, r in zip(names, rel, strict=True) if r < 0]
    extension = None
    if missing:
        msg = (f"output(s) {missing} never depend on the inputs within nx = {nx} derivatives: not a flat output "
               "(the inputs do not reach them)")
    elif chain.rank_max < nu:
        extension = _find_extension(system, chain, box, n_samples, seed, rtol)
        absent = (f"input(s) {', '.join(chain.zero_columns)} do not appear" if chain.zero_columns
                  else "every input appears")
        msg = (f"relative degrees {rel}; the decoupling matrix is singular at every sample (rank {chain.rank_max} < "
               f"{nu}; {absent}): not a flat output with static feedback. Dynamic extension: {extension.message}")
        if extension.found and derive_check:
            ext_sys = extend_system(system, extension.extension)
            extension = _with_derivation(extension, derivation_check(ext_sys, box, seed, rtol))
    elif sum(rel) != nx:
        msg = (f"relative degrees {rel}, sum {sum(rel)} {'<' if sum(rel) < nx else '>'} nx = {nx}: not a flat output "
               f"with static feedback ({_states(nx - sum(rel))} not determined by the output: zero dynamics); the "
               "decoupling matrix is invertible, so a dynamic extension does not help. Choose an output whose "
               "relative degrees sum to nx")
    elif not full:
        msg = (f"relative degrees {rel}, sum {nx} == nx, but the decoupling matrix is singular at "
               f"{100 * chain.singular_fraction:.0f} % of the samples: flat away from its singular set only; shrink "
               "the box to where the system operates")
    # the derivation's verification searches the singular set between the samples: its point decides
    check = derivation_check(system, box, seed, rtol) if derive_check else None
    singular = check.singular_point if check is not None else None
    if flat and singular is not None:
        msg = (f"relative degrees {rel}, sum {nx} == nx, decoupling matrix invertible at every sample but singular "
               f"at {point_text(singular)} (derive_flatness's singular-set search): a flat output away from its "
               "singular set only; shrink the box to where the system operates")
    elif flat:
        msg = f"relative degrees {rel}, sum {nx} == nx, decoupling matrix invertible at every sample: a flat output"
    point = chain.worst_point if chain.rank_min < nu else None
    return CandidateReport(
        output_names=names, output_text=text, relative_degrees=rel, n_states=nx,
        decoupling_rank_min=chain.rank_min, decoupling_rank_max=chain.rank_max,
        decoupling_margin_min=chain.margin_min, singular_fraction=chain.singular_fraction,
        singular_point=point, zero_columns=chain.zero_columns, flat=flat, message=msg,
        derivation=check, extension=extension, singular_set_point=singular,
    )


def _states(k: int) -> str:
    return "1 state is" if k == 1 else f"{k} states are"


def _with_derivation(rep: ExtensionReport, check: DerivationCheck) -> ExtensionReport:
    from dataclasses import replace

    return replace(rep, derivation=check)
