"""Accessibility rank and static-feedback linearizability, tested at the samples of the box.

Accessibility: the rank of the strong accessibility distribution, spanned by the ``g_i`` and
their brackets with ``f`` and the ``g_j`` (built depth by depth, a bracket kept when it raises
the rank at some sample; for a linear system this is the Kalman controllability rank).

Static-feedback linearizability (Jakubczyk-Respondek, Hunt-Su-Meyer) of
``x' = f(x) + g(x) u`` near the box: the distributions ``G_k = span{ad_f^j g_i, j < k}``,
k = 1..n, have constant rank on the box, ``G_n`` has rank n, and every ``G_k`` with rank < n
is involutive: ``rank[G_k] == rank[G_k, [a, b]]`` for every pair of its generators at every
sample. The first failure is reported with the pair and the sample where the bracket is
farthest outside ``G_k``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flatmpc.flatness.analysis.fields import AffineForm, Field, FieldSet

__all__ = ["AccessibilityReport", "BracketFailure", "DistributionRank", "LinearizabilityReport",
           "accessibility", "linearizability"]


def _ad_name(name: str) -> str:
    """The name of ``[f, field]``: ``ad_f g``, ``ad_f^2 g``, ... for iterated brackets with f."""
    if name.startswith("g_"):
        return f"ad_f {name}"
    if name.startswith("ad_f ") and name[5:].startswith("g_"):
        return f"ad_f^2 {name[5:]}"
    if name.startswith("ad_f^"):
        k, _, rest = name[5:].partition(" ")
        if k.isdigit() and rest.startswith("g_"):
            return f"ad_f^{int(k) + 1} {rest}"
    return f"[f, {name}]"


@dataclass(frozen=True)
class AccessibilityReport:
    """Rank of the strong accessibility distribution at the samples.

    Attributes
    ----------
    n : int
        Number of states of the analysed form.
    rank_min, rank_max : int
        Smallest and largest rank over the samples (n: accessible everywhere sampled).
    fields : tuple of str
        The brackets that span it (``g_u``, ``ad_f g_u``, ``[g_a, g_b]``, ...).
    worst_point : dict of str to float
        The sample with the smallest rank (then the smallest margin).
    margin_min : float
        The smallest ``s_rank / s_max`` over the samples.
    """

    n: int
    rank_min: int
    rank_max: int
    fields: tuple[str, ...]
    worst_point: dict[str, float]
    margin_min: float

    @property
    def accessible(self) -> bool:
        """Full rank n at every sample."""
        return self.rank_min == self.n


@dataclass(frozen=True)
class DistributionRank:
    """The rank of ``G_k`` at the samples.

    Attributes
    ----------
    k : int
        ``G_k = span{ad_f^j g_i, j < k}``.
    rank_min, rank_max : int
        Smallest and largest rank over the samples.
    margin_min : float
        The smallest ``s_rank / s_max`` over the samples.
    worst_point : dict of str to float
        The sample with the smallest rank, then the smallest margin.
    """

    k: int
    rank_min: int
    rank_max: int
    margin_min: float
    worst_point: dict[str, float]


@dataclass(frozen=True)
class BracketFailure:
    """Why the test failed: a bracket outside ``G_k``, a rank that varies, or ``G_n`` short of n.

    Attributes
    ----------
    k : int
        The distribution ``G_k`` concerned.
    kind : {"involutivity", "rank_varies", "rank_deficient"}
        What failed.
    a, b : str
        The generators whose bracket leaves ``G_k`` (empty for the rank failures).
    point : dict of str to float
        The sample where the bracket is farthest outside ``G_k`` (or where the rank is smallest).
    outside : float
        ``s_(r+1) / s_max`` of ``[G_k, [a, b]]`` at that point (0 for the rank failures).
    fraction : float
        Share of the samples where it fails.
    """

    k: int
    kind: str
    a: str
    b: str
    point: dict[str, float]
    outside: float
    fraction: float

    def describe(self) -> str:
        """One sentence."""
        where = ", ".join(f"{k} = {v:.4g}" for k, v in self.point.items())
        if self.kind == "involutivity":
            return (f"G_{self.k} is not involutive: [{self.a}, {self.b}] is outside G_{self.k} at "
                    f"{100 * self.fraction:.0f} % of the samples (share outside {self.outside:.3g} at {where})")
        if self.kind == "rank_varies":
            return (f"the rank of G_{self.k} is not constant on the box (it drops at {100 * self.fraction:.0f} % "
                    f"of the samples, e.g. at {where}): the box contains a singular point of the distributions")
        return (f"G_{self.k} stops growing below full rank (rank < n at {100 * self.fraction:.0f} % of the "
                f"samples, e.g. at {where}): the system is not controllable there")


@dataclass(frozen=True)
class LinearizabilityReport:
    """Static-feedback linearizability of the control-affine form on the box.

    Attributes
    ----------
    linearizable : bool
        The conditions of the module docstring hold at every sample.
    distributions : tuple of DistributionRank
        ``G_1, G_2, ...`` up to the first of full rank (or the failure).
    failure : BracketFailure or None
        The first condition that fails.
    brackets_checked : int
        Number of involutivity brackets evaluated.
    """

    linearizable: bool
    distributions: tuple[DistributionRank, ...]
    failure: BracketFailure | None
    brackets_checked: int


def _worst(fs: FieldSet, ranks: np.ndarray, margin: np.ndarray) -> int:
    order = np.lexsort((margin, ranks))
    return int(order[0])


def accessibility(form: AffineForm, fs: FieldSet) -> AccessibilityReport:
    """The strong accessibility rank (module docstring) at the samples of ``fs``."""
    n, m = form.n, form.m
    g = [fs.field(f"g_{form.input_names[i]}", form.g[:, i]) for i in range(m)]
    basis: list[Field] = []
    layer: list[Field] = []
    for cand in g:
        if np.any(fs.excess(basis, cand)[0]):
            basis.append(cand)
            layer.append(cand)
    for _ in range(n):
        ranks, _ = fs.ranks(basis)
        if (ranks.size and ranks.min() == n) or not layer:
            break
        nxt: list[Field] = []
        for c in layer:
            for a_name, a in (("f", form.f0), *((gi.name, gi.expr) for gi in g)):
                name = _ad_name(c.name) if a_name == "f" else f"[{a_name}, {c.name}]"
                left = Field(a_name, a, np.zeros(0), np.zeros(0))
                cand = fs.bracket(name, left, c)
                if np.any(fs.excess(basis, cand)[0]):
                    basis.append(cand)
                    nxt.append(cand)
        layer = nxt
    ranks, margin = fs.ranks(basis)
    k = _worst(fs, ranks, margin)
    return AccessibilityReport(
        n=n, rank_min=int(ranks.min()), rank_max=int(ranks.max()), fields=tuple(b.name for b in basis),
        worst_point=fs.point(k), margin_min=float(margin.min()),
    )


def linearizability(form: AffineForm, fs: FieldSet) -> LinearizabilityReport:
    """The static-feedback linearizability test of the module docstring."""
    n, m = form.n, form.m
    gens: list[Field] = []
    last = [fs.field(f"g_{form.input_names[i]}", form.g[:, i]) for i in range(m)]
    f0 = Field("f", form.f0, np.zeros(0), np.zeros(0))
    dists: list[DistributionRank] = []
    checked = 0
    prev_rank = -1
    for k in range(1, n + 1):
        if k > 1:
            last = [fs.bracket(_ad_name(c.name), f0, c) for c in last]
        n_old = len(gens)
        gens = gens + last
        ranks, margin = fs.ranks(gens)
        w = _worst(fs, ranks, margin)
        dists.append(DistributionRank(k, int(ranks.min()), int(ranks.max()), float(margin.min()), fs.point(w)))
        if ranks.min() != ranks.max():
            frac = float(np.mean(ranks < ranks.max()))
            fail = BracketFailure(k, "rank_varies", "", "", fs.point(w), 0.0, frac)
            return LinearizabilityReport(False, tuple(dists), fail, checked)
        rank = int(ranks.min())
        if rank == n:
            return LinearizabilityReport(True, tuple(dists), None, checked)
        if rank == prev_rank:  # G_k == G_(k-1): the distributions stop growing below n
            fail = BracketFailure(k, "rank_deficient", "", "", fs.point(w), 0.0, 1.0)
            return LinearizabilityReport(False, tuple(dists), fail, checked)
        prev_rank = rank
        for i in range(len(gens)):
            for j in range(max(i + 1, n_old), len(gens)):
                a, b = gens[i], gens[j]
                br = fs.bracket(f"[{a.name}, {b.name}]", a, b)
                checked += 1
                raises, outside = fs.excess(gens, br)
                if np.any(raises):
                    at = int(np.argmax(outside))
                    fail = BracketFailure(k, "involutivity", a.name, b.name, fs.point(at), float(outside[at]),
                                          float(np.mean(raises)))
                    return LinearizabilityReport(False, tuple(dists), fail, checked)
    ranks, margin = fs.ranks(gens)
    w = _worst(fs, ranks, margin)
    fail = BracketFailure(n, "rank_deficient", "", "", fs.point(w), 0.0, float(np.mean(ranks < n)))
    return LinearizabilityReport(False, tuple(dists), fail, checked)
