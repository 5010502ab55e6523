"""Scenario files: config/scenarios/*.yaml onto `Scenario`, through the companion's one config loader.

Any key left out keeps its default; errors name the key, as they do for the companion's configs.
"""
from __future__ import annotations

from pathlib import Path

from companion.config_loader import ConfigError, build, find_yaml, read_yaml
from sitl_mock.sim.faults import Faults
from sitl_mock.sim.scenario import Scenario

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
ScenarioError = ConfigError


def scenario_from_dict(data: dict) -> Scenario:
    return build(Scenario, data, "scenario")


def load_faults(path: str) -> Faults:
    """`sitl-mock --faults FILE`: a mapping with `link:` and `camera:` sections, as a scenario's `faults:`."""
    return build(Faults, read_yaml(Path(path)), f"faults {path}")


def load_scenario(name_or_path: str | None = None) -> Scenario:
    """A scenario by file path, or by name of a file in config/scenarios/; None gives the defaults."""
    if name_or_path is None:
        return Scenario()
    return scenario_from_dict(read_yaml(find_yaml(name_or_path, CONFIG_DIR / "scenarios", "scenario")))
