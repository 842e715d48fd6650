"""The package's version: written once, in pyproject.toml, and read from its metadata."""

from __future__ import annotations

import importlib.metadata
import tomllib
from pathlib import Path

import app

ROOT = Path(__file__).resolve().parents[1]


def test_the_version_is_pyprojects_from_the_package_metadata() -> None:
    written = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["version"]
    assert app.__version__ == importlib.metadata.version("ur5-atgp") == written


def test_no_module_restates_the_version() -> None:
    restated = [
        str(path.relative_to(ROOT))
        for path in (ROOT / "app").rglob("*.py")
        if f'"{app.__version__}"' in path.read_text(encoding="utf-8")
    ]
    assert restated == []
