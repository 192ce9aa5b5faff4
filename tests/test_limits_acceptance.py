"""The limits acceptance list, asserted: ``benchmarks/limits_acceptance.py --quick`` (Np = 10 and 20).

One run of the harness (module fixture, about a minute), then one test per acceptance item; each
failure lists the cases and horizons where the item fails with the measured numbers.
"""

from __future__ import annotations

import importlib.util
import sys
import warnings
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

HARNESS = Path(__file__).resolve().parent.parent / "benchmarks" / "limits_acceptance.py"


def _harness():
    spec = importlib.util.spec_from_file_location("limits_acceptance", HARNESS)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def items():
    la = _harness()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        data = la.run([10, 20], quick=True, progress=lambda line: None)
    return data["items"]


def _failing(items, prefix):
    chosen = [it for it in items if it["item"].startswith(prefix)]
    assert chosen, f"no {prefix} items were judged"
    return [f"{it['case']} Np={it['Np']}: {it['detail']}" for it in chosen if not it["passed"]]


@pytest.mark.parametrize("prefix", ["fair", "A1 cost", "A2 soft excess", "A3 bounded", "A4 inputs", "A5 exit",
                                    "A6 timing"])
def test_acceptance_item(items, prefix):
    if prefix == "fair":
        bad = [f"{it['case']} Np={it['Np']}: {it['detail']}" for it in items if it["item"] == "fair"]
    else:
        bad = _failing(items, prefix)
    assert not bad, f"{prefix} fails on {len(bad)} run(s):\n" + "\n".join(bad)
