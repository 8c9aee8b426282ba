"""Every public definition of the library says what it is (numpydoc style, units where there are any)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1] / "src" / "metastable"


def _public_definitions(path: Path):
    tree = ast.parse(path.read_text(), str(path))
    yield "module", tree
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and not node.name.startswith("_"):
            yield node.name, node
            if isinstance(node, ast.ClassDef):
                for sub in node.body:
                    if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)) and not sub.name.startswith("_"):
                        yield f"{node.name}.{sub.name}", sub


def test_every_public_definition_has_a_docstring():
    missing = []
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        for name, node in _public_definitions(path):
            if path.name == "__init__.py" and name == "module" and not path.read_text().strip():
                continue
            if not ast.get_docstring(node):
                missing.append(f"{path.relative_to(PACKAGE_DIR.parent)}:{getattr(node, 'lineno', 1)} {name}")
    assert not missing, "public definitions without a docstring:\n" + "\n".join(missing)
