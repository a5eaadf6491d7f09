"""Strict dataclass configs: from_dict / to_dict / `--key=value` overrides / JSON files.

Every entry point has one frozen config dataclass. Unknown keys and wrong types are errors
that name the key (a typo must never be silently ignored, unlike highway-env's configure()).

    cfg = from_dict(TrainConfig, {"lr": 3e-4, "model": {"d_model": 128}})
    cfg = apply_overrides(cfg, ["lr=1e-3", "model.num_layers=2"])
    save_json(to_dict(cfg), "run/config.json")
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config key is unknown, missing or of the wrong type. The message names it."""


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if dataclasses.is_dataclass(value) and isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(
                f"config key {key!r}: expected a mapping for {tp.__name__}, got {value!r}"
            )
        return from_dict(tp, value, _prefix=key + ".")
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"config key {key!r}: {value!r} does not fit {tp}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"config key {key!r}: {value!r} is not one of {list(args)}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"config key {key!r}: expected a list, got {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if origin is tuple and args:
            if len(args) != len(value):
                raise ConfigError(
                    f"config key {key!r}: expected {len(args)} items, got {len(value)}"
                )
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(args, value)))
        inner = args[0] if args else Any
        out = [_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"config key {key!r}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key {key!r}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key {key!r}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"config key {key!r}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key {key!r}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any], _prefix: str = "") -> T:
    """Build dataclass `cls` from a mapping; unknown keys and wrong types raise ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"config {_prefix.rstrip('.') or cls.__name__}: expected a mapping, got {data!r}"
        )
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        import difflib

        hint = difflib.get_close_matches(unknown[0], names, n=1)
        extra = f" (did you mean {_prefix + hint[0]!r}?)" if hint else ""
        raise ConfigError(
            f"unknown config key {_prefix + unknown[0]!r} for {cls.__name__}{extra}; "
            f"known keys: {', '.join(sorted(names))}"
        )
    kwargs = {k: _coerce(v, hints[k], _prefix + k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"config {cls.__name__}: {e}") from None


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict (tuples become lists)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, list | tuple):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return conv(cfg)


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        low = text.lower()
        if low in ("true", "false"):
            return low == "true"
        if low in ("none", "null"):
            return None
        return text


def apply_overrides(cfg: T, overrides: list[str] | tuple[str, ...]) -> T:
    """Apply `key=value` / `a.b=value` strings (values parsed as JSON when they parse)."""
    data = to_dict(cfg)
    for item in overrides:
        item = item.removeprefix("--")
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value")
        key, text = item.split("=", 1)
        node = data
        parts = key.split(".")
        for p in parts[:-1]:
            if p not in node or not isinstance(node[p], dict):
                raise ConfigError(f"unknown config key {key!r} (no section {p!r})")
            node = node[p]
        if parts[-1] not in node:
            # Let from_dict produce the error with a suggestion.
            node[parts[-1]] = _parse_value(text)
        else:
            old = node[parts[-1]]
            val = _parse_value(text)
            if isinstance(old, float) and isinstance(val, int) and not isinstance(val, bool):
                val = float(val)
            node[parts[-1]] = val
    return from_dict(type(cfg), data)


def os_error_text(e: OSError) -> str:
    """'permission denied' / 'is a directory' / ...: an OSError without its file name, for
    messages that name the file themselves."""
    if isinstance(e, FileNotFoundError):
        return "does not exist"
    if isinstance(e, IsADirectoryError):
        return "is a directory, not a file"
    if isinstance(e, PermissionError):
        return "cannot be read (permission denied)"
    return f"cannot be read ({e.strerror or type(e).__name__})"


def read_json(
    path: str | os.PathLike, what: str = "file", error: type[Exception] = ConfigError
) -> Any:
    """The parsed JSON file at `path`. Every way the file can be unusable (missing, a
    directory, unreadable, empty, not UTF-8, not JSON) raises `error` with one line that
    names the file (`what` says which file it is, e.g. "config file")."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise error(f"{what} {p} {os_error_text(e)}") from None
    if not raw.strip():
        raise error(f"{what} {p} is empty (expected JSON)")
    try:
        return json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise error(f"{what} {p} is not valid JSON: not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise error(f"{what} {p} is not valid JSON: {e}") from None


def read_json_object(
    path: str | os.PathLike, what: str = "file", error: type[Exception] = ConfigError
) -> dict[str, Any]:
    """`read_json` of a file that must hold a JSON object."""
    data = read_json(path, what, error)
    if not isinstance(data, dict):
        raise error(f"{what} {path}: expected a JSON object, got {type(data).__name__}")
    return data


def merge_config(
    base: T, layers: Sequence[tuple[str, dict[str, Any]]] = (), overrides: Sequence[str] = ()
) -> T:
    """The one way a run's config is resolved: `base` <- each (name, JSON object) layer in
    order, deep-merged (a nested object updates only the keys it names) <- `key=value`
    overrides. An unknown key or a wrong type is a ConfigError naming the layers merged in."""
    data = to_dict(base)
    for name, layer in layers:
        _deep_update(data, layer, name)
    try:
        cfg = from_dict(type(base), data)
    except ConfigError as e:
        if not layers:
            raise
        raise ConfigError(f"{' / '.join(name for name, _ in layers)}: {e}") from None
    return apply_overrides(cfg, list(overrides)) if overrides else cfg


def load_config(
    cls: type[T], path: str | os.PathLike | None, overrides: Sequence[str] | None = None
) -> T:
    """Defaults <- JSON file (optional) <- overrides (`merge_config` with one file)."""
    layers = []
    if path is not None:
        p = Path(path)
        layers.append((f"config file {p}", read_json_object(p, "config file")))
    return merge_config(cls(), layers, overrides or ())


def _deep_update(base: dict, new: dict, where: str, prefix: str = "") -> None:
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _deep_update(base[k], v, where, prefix + k + ".")
        else:
            base[k] = v


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write a file so a reader sees the old or the new content, never half of it."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_json(obj: Any, path: str | os.PathLike) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")
