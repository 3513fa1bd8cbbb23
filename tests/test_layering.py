"""The package layers import downwards only: common < envs < encoders, world_models < agents < recipes.

Every ``import`` / ``from ... import`` in a package's files counts, also those inside functions and
``TYPE_CHECKING`` blocks (a lazy import is still a dependency), plus module names given as strings to
``importlib.import_module`` and ``lazy_exports`` (PEP 562 exports load their submodule by name).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("common", "envs", "encoders", "world_models", "agents", "recipes")

FORBIDDEN = {
    "common": {"envs", "encoders", "world_models", "agents", "recipes"},
    "envs": {"encoders", "world_models", "agents", "recipes"},
    "encoders": {"agents", "recipes"},
    "world_models": {"agents", "recipes"},
    "agents": {"recipes"},
}
"""package -> project packages it must not import."""


def _string_constants(node: ast.AST) -> list[str]:
    return [n.value for n in ast.walk(node) if isinstance(n, ast.Constant) and isinstance(n.value, str)]


def imported_modules(source: str) -> set[str]:
    """Absolute module names ``source`` imports (statements anywhere, plus by-name imports)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Call):
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
            if called in ("import_module", "lazy_exports", "__import__"):
                names.update(s for arg in node.args for s in _string_constants(arg) if "." in s or s in PROJECT)
        elif isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "_EXPORTS" for t in node.targets):
            names.update(_string_constants(node.value))
    return names


def layer_violations(package: str) -> list[str]:
    """``"file: imports module"`` for every import of a package that ``package`` must not use."""
    found = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for module in sorted(imported_modules(path.read_text())):
            if module.split(".")[0] in FORBIDDEN[package]:
                found.append(f"{path.relative_to(ROOT)}: imports {module}")
    return found


def test_the_scanner_sees_lazy_and_by_name_imports():
    source = '''
from typing import TYPE_CHECKING
if TYPE_CHECKING:
    from agents.imitation import AgentParts
def build():
    import recipes.dp3
    return importlib.import_module("agents.registry")
_EXPORTS = {"Thing": "world_models.gaussians"}
'''
    assert imported_modules(source) >= {"agents.imitation", "recipes.dp3", "agents.registry",
                                        "world_models.gaussians", "typing"}
    assert imported_modules("from . import sibling\nx = 'agents.dp3'") == set()  # relative imports, plain text


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_lower_layers(package):
    assert (ROOT / package / "__init__.py").exists()
    assert layer_violations(package) == []
