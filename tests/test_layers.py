"""Layering: the core (motionlm/, but its CLI) imports neither motionlm.train nor
motionlm.eval, and motionlm.train never imports motionlm.eval (DAgger's round evaluation is
passed in by motionlm.cli.dagger). Checked on the source, function-level imports included."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def _offending(files: list[Path], banned: tuple[str, ...]) -> list[str]:
    return sorted(
        f"{p.relative_to(ROOT)}: {name}"
        for p in files
        for name in _imports(p)
        if any(name == b or name.startswith(b + ".") for b in banned)
    )


@pytest.mark.parametrize(
    "folder,skip,banned",
    [
        ("motionlm", ("cli",), ("motionlm.train", "motionlm.eval")),
        ("train", (), ("motionlm.eval",)),
    ],
)
def test_layer_does_not_import_upwards(folder, skip, banned):
    base = ROOT / folder
    files = [p for p in base.rglob("*.py") if p.relative_to(base).parts[0] not in skip]
    assert files
    assert _offending(files, banned) == []
