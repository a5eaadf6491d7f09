"""The package's layers import one way: core <- tokenizer <- train / eval <- cli.

- nothing in the core (`motionlm/` outside `motionlm/cli/`) or in `tokenizer/` imports
  motionlm.train, motionlm.eval or motionlm.cli;
- `train/` does not import motionlm.eval (evaluation is passed in) or motionlm.cli;
- `eval/` does not import motionlm.cli;
- only `motionlm/cli/` parses arguments (imports argparse).
Imports inside functions count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {  # folder -> module prefixes it must not import
    "motionlm": ("motionlm.train", "motionlm.eval", "motionlm.cli"),
    "tokenizer": ("motionlm.train", "motionlm.eval", "motionlm.cli"),
    "train": ("motionlm.eval", "motionlm.cli"),
    "eval": ("motionlm.cli",),
}


def imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def files(folder: str) -> list[Path]:
    fs = sorted((ROOT / folder).rglob("*.py"))
    if folder == "motionlm":
        fs = [f for f in fs if "cli" not in f.relative_to(ROOT / folder).parts]
    return fs


@pytest.mark.parametrize("folder", sorted(LAYERS))
def test_imports_run_one_way(folder):
    bad = []
    for f in files(folder):
        for mod in imports(f):
            if any(mod == p or mod.startswith(p + ".") for p in LAYERS[folder]):
                bad.append(f"{f.relative_to(ROOT)} imports {mod}")
    assert not bad, "\n".join(bad)


def test_only_the_cli_parses_arguments():
    bad = [
        str(f.relative_to(ROOT))
        for folder in LAYERS
        for f in files(folder)
        if "argparse" in imports(f)
    ]
    assert not bad, bad


def test_the_checker_sees_imports_inside_functions(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from motionlm.eval.metrics import x\n    import argparse\n")
    assert {"motionlm.eval.metrics", "argparse"} <= imports(f)
