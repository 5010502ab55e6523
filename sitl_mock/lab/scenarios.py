"""Scenario files: config/scenarios/*.yaml onto `Scenario`, through the companion's one config loader.

Any key left out keeps its default; errors name the key, as they do for the companion's configs.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from companion.config_loader import ConfigError, build, find_yaml, read_yaml
from sitl_mock.sim.faults import Faults
from sitl_mock.sim.scenario import Scenario

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
ScenarioError = ConfigError
# The paper flew an AR.Drone in tum_simulator, whose horizontal speed limit this is; its experiments
# (config/scenarios/*, the campaigns of Table 2 and Figure 10) keep it, on whichever vehicle model.
PAPER_VMAX_XY_MPS = 2.0


def scenario_from_dict(data: dict) -> Scenario:
    return build(Scenario, data, "scenario")


def load_faults(path: str) -> Faults:
    """`sitl-mock --faults FILE`: a mapping with `link:` and `camera:` sections, as a scenario's `faults:`."""
    return build(Faults, read_yaml(Path(path)), f"faults {path}")


def paper_scenario() -> Scenario:
    """The built-in world with the paper's horizontal speed limit: what campaigns start from without --sim."""
    base = Scenario()
    vehicle = dataclasses.replace(base.world.vehicle, vmax_xy_mps=PAPER_VMAX_XY_MPS)
    return dataclasses.replace(base, world=dataclasses.replace(base.world, vehicle=vehicle))


def with_wind(scenario: Scenario, speed_mps: float | None, from_deg: float = 0.0,
              gust_std_mps: float | None = None) -> Scenario:
    """The scenario with a steady wind of speed_mps blowing from from_deg (0 north, 90 east) and gusts of
    gust_std_mps; None keeps the scenario's mean wind or gusts."""
    wind = scenario.world.wind
    if speed_mps is not None:
        frm = math.radians(from_deg)
        wind = dataclasses.replace(wind, north_mps=-speed_mps * math.cos(frm), east_mps=-speed_mps * math.sin(frm))
    if gust_std_mps is not None:
        wind = dataclasses.replace(wind, gust_std_mps=gust_std_mps)
    return dataclasses.replace(scenario, world=dataclasses.replace(scenario.world, wind=wind))


def campaign_base(sim: str | None) -> Scenario:
    """The scenario a campaign starts from: the named one, else the paper's (`paper_scenario`)."""
    return paper_scenario() if sim is None else load_scenario(sim)


def load_scenario(name_or_path: str | None = None) -> Scenario:
    """A scenario by file path, or by name of a file in config/scenarios/; None gives the defaults."""
    if name_or_path is None:
        return Scenario()
    return scenario_from_dict(read_yaml(find_yaml(name_or_path, CONFIG_DIR / "scenarios", "scenario")))
