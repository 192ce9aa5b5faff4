"""A sweep spec expanded into rows: one closed-loop run each.

Call contract
-------------
``expand(spec) -> list[Row]``, deterministic for a spec. For each controller (in the spec's
order), the cartesian product of the grid axes that apply to it (the global ones and its own,
:meth:`SweepSpec.axes_for`), times the samples i = 0 .. n-1:

* ``"grid"``: n Monte Carlo replicates per grid point;
* ``"random"``: each range axis drawn uniformly (log-uniformly for ``log:`` keys) from
  ``default_rng(SeedSequence([seed, 1, i]))``, one draw per axis in key order;
* ``"lhs"``: one Latin hypercube design (:class:`scipy.stats.qmc.LatinHypercube`, seeded with the
  sweep seed) over the range axes and the dispersed plant parameters (in key order); its row i
  gives sample i's range values and the quantiles of its plant parameters.

Sample i has the run seed ``SeedSequence([seed, i]).generate_state(1)[0]`` whatever the
controller and grid point (common random numbers: every controller meets the same plants, noise
and draws), and random/LHS values of an axis are shared by the controllers it applies to.

A row's id hashes the parts of the spec that define the experiment (:data:`EXPERIMENT_FIELDS`:
model, named scenario, seed, sampling method, scenario overrides, base road, plant dispersions,
noise, reference), the controller, the sample, the seed and the row's axis
values, so a row keeps its id when the spec grows (more samples, controllers or grid values)
and resuming a folder runs only the new rows.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import dataclass

import numpy as np

from flatmpc.sweep.spec import SweepSpec, _plain
from flatmpc.uncertainty import Dispersion

__all__ = ["EXPERIMENT_FIELDS", "Row", "changed_fields", "expand", "experiment_key", "run_seed"]

EXPERIMENT_FIELDS = ("model", "scenario", "seed", "method", "duration", "Ts", "road", "input_hold", "plant", "noise",
                     "reference")
"""The spec fields every row of a sweep depends on (the rest, controllers, axes and n, add or remove rows)."""


@dataclass(frozen=True)
class Row:
    """One run of a sweep.

    Attributes
    ----------
    row_id : str
        Stable id (module docstring), 16 hex digits.
    controller : str
        Registry name.
    sample : int
        Sample index i.
    seed : int
        Run seed (plant dispersions and noise).
    values : tuple of (key, value)
        The grid and range values of this run, by axis key.
    quantiles : tuple of (parameter, u)
        LHS quantiles of the dispersed plant parameters (empty otherwise).
    """

    row_id: str
    controller: str
    sample: int
    seed: int
    values: tuple[tuple[str, object], ...]
    quantiles: tuple[tuple[str, float], ...] = ()

    @property
    def value_map(self) -> dict[str, object]:
        """``values`` as a dict."""
        return dict(self.values)


def experiment_key(spec: SweepSpec) -> str:
    """Hash of the spec's experiment definition (everything but controllers, axes and n)."""
    data = {k: _plain(getattr(spec, k)) for k in ("model", "seed", "method", "duration", "Ts", "road", "input_hold",
                                                    "plant", "noise")}
    # (absent from the key when not given: ids of older specs stay valid)
    if spec.scenario is not None:
        data["scenario_name"] = spec.scenario
    if spec.reference is not None:
        data["reference"] = _plain(spec.reference)
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=repr).encode()).hexdigest()[:16]


def changed_fields(old: SweepSpec, new: SweepSpec) -> list[tuple[str, str, str]]:
    """The :data:`EXPERIMENT_FIELDS` that differ between two specs, as (field, old, new) JSON texts."""
    out = []
    for k in EXPERIMENT_FIELDS:
        a, b = (json.dumps(_plain(getattr(s, k)), sort_keys=True, default=repr) for s in (old, new))
        if a != b:
            out.append((k, a, b))
    return out


def run_seed(spec: SweepSpec, i: int) -> int:
    """The run seed of sample i."""
    return int(np.random.SeedSequence([spec.seed, i]).generate_state(1)[0])


def _lhs(spec: SweepSpec, dims: int) -> np.ndarray:
    from scipy.stats import qmc

    if dims == 0:
        return np.zeros((spec.n, 0))
    return qmc.LatinHypercube(d=dims, rng=np.random.default_rng(spec.seed)).random(spec.n)


def expand(spec: SweepSpec) -> list[Row]:
    """Every run of ``spec`` (module docstring)."""
    ranges = sorted(spec.ranges, key=lambda r: r.key)
    dispersed = sorted(k for k, v in spec.plant.items() if isinstance(v, Dispersion))
    if spec.method == "lhs":
        design = _lhs(spec, len(ranges) + len(dispersed))
    samples: list[tuple[dict[str, float], tuple[tuple[str, float], ...]]] = []
    for i in range(spec.n):
        if spec.method == "lhs":
            u = design[i]
            vals = {r.key: r.at(float(u[j])) for j, r in enumerate(ranges)}
            q = tuple((k, float(u[len(ranges) + j])) for j, k in enumerate(dispersed))
        elif spec.method == "random":
            rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 1, i]))
            vals = {r.key: r.at(float(rng.uniform())) for r in ranges}
            q = ()
        else:
            vals, q = {}, ()
        samples.append((vals, q))
    base = experiment_key(spec)
    rows: list[Row] = []
    for c in spec.controllers:
        axes, mine = spec.axes_for(c)
        keys = [a.key for a in axes]
        for combo in itertools.product(*[a.values for a in axes]):
            point = dict(zip(keys, combo, strict=True))
            for i, (vals, q) in enumerate(samples):
                values = dict(point)
                values.update({r.key: vals[r.key] for r in mine})
                seed = run_seed(spec, i)
                items = tuple(sorted(values.items()))
                ident = json.dumps([base, c, i, seed, _plain(list(items)), list(q)], default=repr)
                rid = hashlib.sha256(ident.encode()).hexdigest()[:16]
                rows.append(Row(rid, c, i, seed, items, q))
    return rows
