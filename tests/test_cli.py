"""The `motionlm` command: every command module has the same shape, argument parsing lives in
motionlm/cli only, and the shared option parsers."""

from __future__ import annotations

import argparse
import importlib
import re
from pathlib import Path

import pytest

from motionlm.cli import COMMANDS, add_env_config_arg, main, parse_env_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_module_builds_its_parser(name):
    module = importlib.import_module(COMMANDS[name][0])
    assert callable(module.add_cli) and callable(module.run_cli)
    parser = argparse.ArgumentParser(prog=f"motionlm {name}")
    module.add_cli(parser)
    assert parser.format_help()


def test_argparse_is_imported_only_by_the_cli():
    users = {
        str(p.relative_to(ROOT))
        for folder in ("motionlm", "train", "eval", "tokenizer")
        for p in (ROOT / folder).rglob("*.py")
        if re.search(r"^\s*import argparse", p.read_text(), re.M)
    }
    # motionlm/export.py and eval/dagger.py still parse their own arguments.
    outside = users - {"motionlm/export.py", "eval/dagger.py"}
    assert outside and all(u.startswith("motionlm/cli/") for u in outside), sorted(outside)


def test_env_config_values_are_json_where_they_parse():
    got = parse_env_config(["duration=20", " lanes_count =3", "other_vehicles_type=a.B", "x=[1,2]"])
    assert got == {"duration": 20, "lanes_count": 3, "other_vehicles_type": "a.B", "x": [1, 2]}
    assert parse_env_config(None) == {} and parse_env_config([]) == {}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_env_config(["duration"])
    parser = argparse.ArgumentParser()
    add_env_config_arg(parser)
    args = parser.parse_args(["--env-config", "duration=2", "vehicles_count=5"])
    assert parse_env_config(args.env_config) == {"duration": 2, "vehicles_count": 5}


def test_usage_lists_every_command(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    assert all(f"  {name}" in out for name in COMMANDS)
    assert main(["nope"]) == 2
