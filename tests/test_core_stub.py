"""The `_core` type stub (sne/_core.pyi) names every binding of the compiled module."""
from __future__ import annotations

import ast
from pathlib import Path

from sne import _core

STUB = Path(__file__).resolve().parents[1] / "sne" / "_core.pyi"


def test_stub_lists_every_binding():
    tree = ast.parse(STUB.read_text())
    declared = {n.name for n in tree.body if isinstance(n, ast.FunctionDef | ast.ClassDef)}
    declared |= {t.id for n in tree.body if isinstance(n, ast.AnnAssign | ast.Assign)
                 for t in (n.targets if isinstance(n, ast.Assign) else [n.target]) if isinstance(t, ast.Name)}
    public = {name for name in dir(_core) if not name.startswith("_")}
    assert public - declared == set(), f"bindings missing from sne/_core.pyi: {sorted(public - declared)}"
    assert declared - public - {"__all__"} == set(), f"stale names in sne/_core.pyi: {sorted(declared - public)}"
