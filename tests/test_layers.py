"""The import rule: each layer of ``app`` imports only the layers below it.

Bottom to top: ``errors``, ``domain``, ``files``, ``learning``, ``scoring``, ``bundles``,
``runs``, ``analysis``, ``api``, ``cli``. A module may import its own layer and any layer
beneath; an import of a layer above (at module level or inside a function) fails here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

APP = Path(__file__).resolve().parents[1] / "app"
LAYERS = ("errors", "domain", "files", "learning", "scoring", "bundles", "runs", "analysis", "api", "cli")


def layer_of(module: str) -> str | None:
    """The layer of a dotted module name inside ``app`` (None for ``app`` itself and outside)."""
    parts = module.split(".")
    if parts[0] != "app" or len(parts) < 2:
        return None
    return parts[1] if parts[1] in LAYERS else None


def imported_modules(source: str, module: str) -> list[tuple[int, str]]:
    """Every module that ``source`` (the text of ``module``) imports, with its line."""
    found = []
    package = module if module.endswith("__init__") else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing package
                base = package.removesuffix(".__init__").split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            found.append((node.lineno, target))
            # `from app import scoring` names a layer by its attribute
            if target == "app":
                found += [(node.lineno, f"app.{alias.name}") for alias in node.names]
    return found


def violations(root: Path) -> list[str]:
    """``file:line: layer imports higher layer`` for every upward import under ``root``."""
    out = []
    for path in sorted(root.rglob("*.py")):
        module = "app." + ".".join(path.relative_to(root).with_suffix("").parts)
        own = layer_of(module)
        if own is None:
            continue
        for line, target in imported_modules(path.read_text(encoding="utf-8"), module):
            theirs = layer_of(target)
            if theirs is not None and LAYERS.index(theirs) > LAYERS.index(own):
                out.append(f"{path.relative_to(root.parent)}:{line}: {own} imports {theirs} ({target})")
    return out


def test_no_layer_imports_a_layer_above_it() -> None:
    assert violations(APP) == []


def test_every_module_of_app_is_in_a_layer() -> None:
    loose = [p.name for p in APP.iterdir() if p.suffix == ".py" and p.stem not in ("__init__", *LAYERS)]
    packages = [p.name for p in APP.iterdir() if p.is_dir() and p.name != "__pycache__" and p.name not in LAYERS]
    assert loose == [] and packages == []


@pytest.mark.parametrize(
    ("where", "source", "expected"),
    [
        ("domain/study.py", "from app.learning.model import ATGPRegressor\n", "domain imports learning"),
        ("files/atomic.py", "def f():\n    import app.api.main\n", "files imports api"),
        ("bundles/store.py", "from app import cli\n", "bundles imports cli"),
        ("learning/model.py", "from ..runs import train\n", "learning imports runs"),
    ],
)
def test_the_rule_fails_on_an_upward_import(tmp_path: Path, where: str, source: str, expected: str) -> None:
    fake = tmp_path / "app"
    (fake / where).parent.mkdir(parents=True)
    (fake / where).write_text(source, encoding="utf-8")
    (fake / "domain").mkdir(exist_ok=True)
    (fake / "domain" / "kinematics.py").write_text("import numpy\nfrom app.errors import AtgpError\n")
    found = violations(fake)
    assert len(found) == 1 and expected in found[0], found
