import math

import pytest

from sitl_mock.lab.scenarios import CONFIG_DIR, ScenarioError, load_scenario, scenario_from_dict
from sitl_mock.sim.scenario import Scenario


@pytest.mark.parametrize("path", sorted((CONFIG_DIR / "scenarios").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_scenario_loads(path):
    assert isinstance(load_scenario(str(path)), Scenario)


def test_default_scenario_is_the_paper_circle():
    s = load_scenario("default")
    assert s.world.ugv.trajectory == "circular"
    assert (s.world.ugv.v_mps, s.world.ugv.w_radps) == (0.5, 0.05)
    assert s == Scenario()          # the file documents the built-in defaults


def test_degrees_are_converted_at_the_edge():
    s = scenario_from_dict({"world": {"vehicle": {"tilt_max_deg": 10}}})
    assert s.world.vehicle.tilt_max_rad == pytest.approx(math.radians(10))


def test_unknown_key_names_the_key_and_what_is_allowed():
    with pytest.raises(ScenarioError, match=r"scenario\.world\.ugv\.speed: unknown key \(allowed: .*v_mps"):
        scenario_from_dict({"world": {"ugv": {"speed": 1}}})


def test_wrong_type_names_the_key_and_value():
    with pytest.raises(ScenarioError, match=r"scenario\.world\.ugv\.v_mps: 'fast' is not a number"):
        scenario_from_dict({"world": {"ugv": {"v_mps": "fast"}}})


def test_invalid_value_is_refused():
    with pytest.raises(ScenarioError, match="zigzag"):
        scenario_from_dict({"world": {"ugv": {"trajectory": "zigzag"}}})


def test_unknown_scenario_lists_the_known_ones():
    with pytest.raises(ScenarioError, match="known scenarios: .*default"):
        load_scenario("no-such-scenario")
