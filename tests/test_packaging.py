"""The installed package holds every subpackage: pyproject lists packages by name, and an
editable install (the tests') hides one left out, while the images' wheel install lacks it."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(project["tool"]["setuptools"]["packages"])
    found = {
        ".".join(("mfrpinp", *p.parent.relative_to(ROOT / "mfrpinp").parts))
        for p in (ROOT / "mfrpinp").rglob("__init__.py")
        if "__pycache__" not in p.parts
    }
    missing = sorted(found - listed)
    assert not missing, f"packages missing from pyproject.toml: {missing}"
