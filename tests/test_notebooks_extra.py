"""The ``notebooks`` extra holds what opening and running notebooks/ needs, and the READMEs name it."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if not (ROOT / "pyproject.toml").is_file() or not (ROOT / "notebooks" / "README.md").is_file():
    pytest.skip("pyproject.toml or notebooks/ not in this tree", allow_module_level=True)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def test_the_extra_has_jupyter_nbconvert_and_a_kernel() -> None:
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    names = {re.split(r"[<>=!~\[; ]", req, maxsplit=1)[0].lower() for req in extras["notebooks"]}
    assert names & {"jupyterlab", "notebook"} and {"nbconvert", "ipykernel"} <= names, names


@pytest.mark.parametrize("page", ["README.md", "notebooks/README.md"])
def test_the_readmes_name_the_extra(page: str) -> None:
    text = (ROOT / page).read_text()
    assert 'pip install ".[notebooks]"' in text and "jupyter lab" in text
