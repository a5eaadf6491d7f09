"""The `motionlm` command. One subcommand per job; each lives in its own module.

    motionlm collect --env highway --scenes 200 --out data/highway --workers 2 --seed 0
    motionlm data info data/highway
    motionlm data verify data/highway
    motionlm tokenizer stats --data data/highway
    motionlm pretrain --data data/highway --out runs/pre
    motionlm finetune --init runs/pre --data data/highway --out runs/ft
    motionlm dagger --init runs/ft --data data/highway --rounds 2 --episodes 8 --out runs/dagger
    motionlm dagger-probe runs/dagger --data data/highway --out runs/dagger/probe
    motionlm eval --model runs/ft --episodes 20 --seed 1000 --out runs/eval
    motionlm probe gap --model runs/ft --data data/highway
    motionlm export --model runs/ft --format onnx --out runs/export
    motionlm demo --out runs/demo

Modules are imported only when their command runs, so `motionlm data info` does not pay
for importing torch. Each module provides `add_cli(parser)` and `run_cli(args) -> int`.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
from typing import Any

COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("motionlm.cli.collect", "simulate highway-env scenes and log every actor"),
    "data": ("motionlm.cli.data", "inspect or check a dataset (data info DIR, data verify DIR)"),
    "tokenizer": ("motionlm.cli.tokenizer", "fit a k-disks vocabulary, tokenizer stats"),
    "pretrain": ("motionlm.cli.pretrain", "pre-train encoder + decoder on all actors"),
    "finetune": ("motionlm.cli.finetune", "fine-tune on good driving (optionally CAT-K)"),
    "dagger": ("motionlm.cli.dagger", "DAgger / HG-DAgger rounds in closed loop"),
    "dagger-probe": (
        "motionlm.cli.dagger_probe",
        "why a DAgger run does (not) beat BC: labels, visited states, fit",
    ),
    "eval": ("motionlm.cli.eval", "closed-loop / open-loop evaluation, scenario replay"),
    "probe": ("motionlm.cli.probe", "open-loop probes: gap, lane, brake"),
    "viz": ("motionlm.cli.viz", "record a dataset scene to a rerun file"),
    "export": ("motionlm.cli.export", "export a checkpoint to ONNX or torch.export"),
    "demo": ("motionlm.cli.demo", "the whole pipeline end to end"),
}


class CliError(RuntimeError):
    """A user-facing error: printed without a traceback, exit code 2."""


def add_env_config_arg(parser: argparse.ArgumentParser) -> None:
    """`--env-config KEY=VALUE ...`: extra highway-env config keys (collect, eval, probe)."""
    parser.add_argument(
        "--env-config", nargs="*", default=[], metavar="KEY=VALUE", help="highway-env config keys"
    )


def add_backend_args(parser: argparse.ArgumentParser, default: str | None = "local") -> None:
    """`--backend local|ray` and `--address`: where the workers run (motionlm.parallel).
    default=None leaves an unset --backend to a config file (dagger)."""
    parser.add_argument(
        "--backend",
        default=default,
        choices=("local", "ray"),
        help="workers: local processes, or Ray actors (pip install motionlm[ray]); the same "
        "output either way",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="--backend ray: the cluster to join (auto: the running one, ray://HOST:PORT); "
        "default: start a local Ray instance for this run",
    )


def parse_env_config(items: list[str] | None) -> dict[str, Any]:
    """["duration=20", "lanes_count=3"] -> {"duration": 20, "lanes_count": 3}: values parsed as
    JSON where they parse, else kept as strings. Unknown keys are the simulator's to refuse."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--env-config item {item!r} must look like KEY=VALUE")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def _usage() -> str:
    lines = ["usage: motionlm <command> [options]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "`motionlm <command> --help` for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        from motionlm import __version__

        print(__version__)
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"motionlm: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"motionlm {name}", description=COMMANDS[name][1])
    module.add_cli(parser)
    args = parser.parse_args(rest)
    from motionlm.parallel import ParallelError

    try:
        return int(module.run_cli(args) or 0)
    except (CliError, ParallelError, ValueError, FileNotFoundError, KeyError) as e:
        if logging.getLogger().isEnabledFor(logging.DEBUG):
            raise
        _error(name, str(e))
        return 2
    except (PermissionError, IsADirectoryError, NotADirectoryError) as e:
        # A file the loaders open without a check of their own: the OS names it.
        if logging.getLogger().isEnabledFor(logging.DEBUG):
            raise
        _error(name, f"{e.filename}: {e.strerror}" if e.filename else str(e))
        return 2


def _error(command: str, message: str) -> None:
    """The one stderr line of a user-facing error (a message's line breaks become spaces)."""
    print(f"motionlm {command}: error: {' '.join(message.splitlines())}", file=sys.stderr)


if __name__ == "__main__":
    raise SystemExit(main())
