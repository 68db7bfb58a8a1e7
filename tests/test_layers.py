"""The import rules of docs/architecture.md: lower layers never import the layers above them."""

from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "focusgs_warp"

FORBIDDEN = {
    "model": ("focusgs_warp.train", "focusgs_warp.eval", "focusgs_warp.bench", "focusgs_warp.viewer",
              "focusgs_warp.restore", "focusgs_warp.report"),
    "data": ("focusgs_warp.model", "focusgs_warp.train", "focusgs_warp.eval", "focusgs_warp.bench",
             "focusgs_warp.restore"),
    "io": ("focusgs_warp.train", "focusgs_warp.eval", "focusgs_warp.bench", "focusgs_warp.data"),
    "eval": ("focusgs_warp.bench", "focusgs_warp.train.trainer", "focusgs_warp.train.objective"),
}


def imported_modules(path: pathlib.Path) -> list[str]:
    """Every module an ``import`` / ``from ... import`` in ``path`` names, at any depth."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.append(node.module)
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names]
    return out


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layer_imports_point_down(layer):
    bad = [(str(p.relative_to(PACKAGE)), m) for p in sorted((PACKAGE / layer).rglob("*.py"))
           for m in imported_modules(p)
           if m.startswith(FORBIDDEN[layer])]
    assert not bad, f"{layer}/ imports from a layer above it: {bad}"


def test_the_checker_sees_a_forbidden_import(tmp_path):
    """The scan finds imports inside functions too (so the rule above can fail)."""
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from focusgs_warp.train.trainer import Trainer\n")
    assert imported_modules(f) == ["focusgs_warp.train.trainer"]
