"""The package list of pyproject.toml names every subpackage of ``icmplan/`` (it is explicit,
so a new subpackage left out would be missing from an installed, non-editable icmplan)."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_every_subpackage_is_in_the_package_list() -> None:
    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {
        ".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "icmplan").rglob("__init__.py")
    }
    assert found == listed
