"""Scenarios: everything that sets up one simulated world, loaded from YAML.

A scenario file has the sections `world` (with `vehicle`, `ugv`, `platform`,
`sensors`, `wind`), `autopilot` and `camera`, each mapping onto the dataclass
of the same name; any key left out keeps its default. Angles are given in
degrees in YAML (keys ending in `_deg`) and converted here, at the edge.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from sitl_mock.autopilot import AutopilotConfig
from sitl_mock.camera import CameraConfig
from sitl_mock.world import WorldConfig

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"


class ScenarioError(ValueError):
    """A scenario file or option that cannot be used; the message names the key."""


@dataclass(frozen=True)
class Scenario:
    world: WorldConfig = field(default_factory=WorldConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)


def _build(cls: type, data: object, where: str):
    if data is None:
        return cls()
    if not isinstance(data, dict):
        raise ScenarioError(f"{where}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        name = key
        if key.endswith("_deg") and key[:-4] + "_rad" in fields:
            name, value = key[:-4] + "_rad", math.radians(float(value)) if _is_number(value) else value
        elif key.endswith("_deg") and key[:-4] + "_radps" in fields:
            name, value = key[:-4] + "_radps", math.radians(float(value)) if _is_number(value) else value
        if name not in fields:
            allowed = ", ".join(sorted(fields))
            raise ScenarioError(f"{where}.{key}: unknown key (allowed: {allowed})")
        kwargs[name] = _coerce(hints[name], value, f"{where}.{key}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _coerce(hint: object, value: object, where: str):
    if typing.get_origin(hint) in (typing.Union, types.UnionType):   # X | None
        if value is None:
            return None
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, where)
    origin = typing.get_origin(hint)
    if hint is float:
        if not _is_number(value):
            raise ScenarioError(f"{where}: {value!r} is not a number")
        return float(value)
    if hint is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ScenarioError(f"{where}: {value!r} is not an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{where}: {value!r} is not true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{where}: {value!r} is not a string")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)) or not all(_is_number(v) for v in value):
            raise ScenarioError(f"{where}: {value!r} is not a list of numbers")
        return tuple(type(v)(v) for v in value)
    return value


def scenario_from_dict(data: dict) -> Scenario:
    return _build(Scenario, data, "scenario")


def load_scenario(name_or_path: str | None = None) -> Scenario:
    """A scenario by file path, or by name of a file in config/scenarios/; None gives the defaults."""
    if name_or_path is None:
        return Scenario()
    path = Path(name_or_path)
    if not path.exists():
        path = CONFIG_DIR / "scenarios" / f"{name_or_path}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in (CONFIG_DIR / "scenarios").glob("*.yaml"))
        raise ScenarioError(f"scenario {name_or_path!r}: no such file (known scenarios: {', '.join(known)})")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ScenarioError(f"{path}: not valid YAML: {exc}") from None
    return scenario_from_dict(data)
