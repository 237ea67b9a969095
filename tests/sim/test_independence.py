"""The virtual vehicle shares no code with the estimator it tests (style.md principle 12)."""

from __future__ import annotations

import ast
from importlib import resources
from pathlib import Path


def test_sim_imports_nothing_of_the_core():
    offenders = []
    for path in Path(str(resources.files("clutchd.sim"))).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            offenders += [f"{path.name}: {n}" for n in names if n.startswith("clutchd.core")]
    assert offenders == []
