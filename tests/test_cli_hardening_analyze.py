"""``analyze`` names the singular set ``derive`` names: the derivation's singular-set search, one code path.

tests/natural_models/lever_link.py: the moment arm r cos(theta) vanishes at theta = pi/2, inside
the box theta in [-0.5, 1.8], between every Sobol sample of the analysis.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

from flatmpc.cli import main
from flatmpc.flatness import derive_flatness
from flatmpc.flatness.analysis import analyze
from flatmpc.model_loader import load_model

LEVER = Path(__file__).with_name("natural_models") / "lever_link.py"


def test_analyze_reports_the_singular_point_derive_finds():
    system = load_model(str(LEVER)).system
    a = analyze(system)
    derived = derive_flatness(system).verification.singular_point
    assert derived is not None and math.isclose(derived["theta"], math.pi / 2, abs_tol=1e-6)
    c = a.candidate
    assert c.decoupling_rank_min == 1  # every sample misses it
    assert c.singular_set_point == dict(derived) and c.derivation.singular_point == dict(derived)
    assert c.flat and c.flat_away_from_singular_set
    assert "singular at theta = 1.5708" in c.message
    verdict = a.verdict()
    assert verdict.startswith("flat away from its singular set") and "theta = 1.5708" in verdict
    doc = a.to_dict()
    assert doc["candidate"]["singular_set_point"] == dict(derived)
    assert doc["candidate"]["derivation"]["singular_point"] == dict(derived)


def test_analyze_without_the_derive_check_and_a_box_without_the_singular_point():
    system = load_model(str(LEVER)).system
    assert analyze(system, derive_check=False).candidate.singular_set_point is None
    away = analyze(system, box={"theta": (-0.5, 1.2)})
    assert away.candidate.singular_set_point is None and away.verdict().startswith("flat: ")


def test_cli_analyze_and_derive_name_the_same_point(capsys):
    assert main(["derive", str(LEVER)]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if "SINGULAR point of the decoupling matrix" in x)
    point = line.split("(nlpsol search): ")[1].strip()
    assert main(["analyze", str(LEVER)]) == 0
    out = capsys.readouterr().out
    verdict = next(x for x in out.splitlines() if x.startswith("verdict: "))
    assert point in verdict and re.search(r"theta = 1\.5708", point)
    assert main(["analyze", str(LEVER), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert math.isclose(doc["candidate"]["singular_set_point"]["theta"], math.pi / 2, abs_tol=1e-6)
