"""Scenarios: everything that sets up one simulated world, loaded from YAML.

A scenario file has the sections `world` (with `vehicle`, `ugv`, `platform`,
`sensors`, `wind`), `autopilot` and `camera`, each mapping onto the dataclass
of the same name; any key left out keeps its default. Loading goes through
the companion's one config loader, so errors read the same everywhere.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from companion.config_loader import ConfigError, build, find_yaml, read_yaml
from sitl_mock.autopilot import AutopilotConfig
from sitl_mock.camera import CameraConfig
from sitl_mock.world import WorldConfig

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
ScenarioError = ConfigError


@dataclass(frozen=True)
class Scenario:
    world: WorldConfig = field(default_factory=WorldConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)


def scenario_from_dict(data: dict) -> Scenario:
    return build(Scenario, data, "scenario")


def load_scenario(name_or_path: str | None = None) -> Scenario:
    """A scenario by file path, or by name of a file in config/scenarios/; None gives the defaults."""
    if name_or_path is None:
        return Scenario()
    return scenario_from_dict(read_yaml(find_yaml(name_or_path, CONFIG_DIR / "scenarios", "scenario")))
