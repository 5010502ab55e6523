"""The one configuration loader: YAML mappings onto typed, frozen dataclasses.

Each part of the program declares its own settings as a dataclass next to the
code that uses them; this module builds them from plain data (loaded from
YAML by the shell) and refuses anything it cannot use with an error naming
the key, the value and what is allowed. Angles are given in degrees in YAML
(`*_deg` keys) and converted here, at the edge, to the `*_rad` / `*_radps`
fields the code uses.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path

import yaml


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key."""


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _key_text(key: object) -> str:
    """A key as an error message shows it: as written, or quoted if it is not one printable line."""
    return key if isinstance(key, str) and key.isprintable() else repr(key)


def build(cls: type, data: object, where: str):
    """An instance of dataclass `cls` from a mapping; keys left out keep their defaults."""
    if data is None:
        return cls()
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        name = key
        if isinstance(key, str) and key.endswith("_deg"):
            for suffix in ("_rad", "_radps"):
                if key[:-4] + suffix in fields:
                    if not _is_number(value):
                        raise ConfigError(f"{where}.{_key_text(key)}: {value!r} is not a number")
                    name, value = key[:-4] + suffix, math.radians(float(value))
        if name not in fields:
            raise ConfigError(f"{where}.{_key_text(key)}: unknown key (allowed: {', '.join(sorted(fields))})")
        kwargs[name] = _coerce(hints[name], value, f"{where}.{_key_text(key)}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _coerce(hint: object, value: object, where: str):
    if typing.get_origin(hint) in (typing.Union, types.UnionType):   # X | None
        if value is None:
            return None
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if dataclasses.is_dataclass(hint):
        return build(hint, value, where)
    if hint is float:
        if not _is_number(value):
            raise ConfigError(f"{where}: {value!r} is not a number")
        return float(value)
    if hint is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{where}: {value!r} is not an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {value!r} is not true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {value!r} is not a string")
        return value
    if typing.get_origin(hint) is tuple:
        if not isinstance(value, (list, tuple)) or not all(_is_number(v) for v in value):
            raise ConfigError(f"{where}: {value!r} is not a list of numbers")
        return tuple(value)
    return value


def find_yaml(name_or_path: str, folder: Path, what: str) -> Path:
    """A YAML file by path, or by name of a file in folder; ConfigError listing the known names if neither."""
    path = Path(name_or_path)
    if not path.exists():
        path = folder / f"{name_or_path}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in folder.glob("*.yaml"))
        raise ConfigError(f"{what} {name_or_path!r}: no such file (known {what}s: {', '.join(known)})")
    return path


def read_yaml(path: Path) -> dict:
    """A YAML file as a mapping; a missing or malformed file is a ConfigError naming it."""
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data

