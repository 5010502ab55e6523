import math

import pytest

from sitl_mock.lab.scenarios import (CONFIG_DIR, PAPER_VMAX_XY_MPS, ScenarioError, campaign_base, load_scenario,
                                     paper_scenario, scenario_from_dict)
from sitl_mock.sim.scenario import Scenario


@pytest.mark.parametrize("path", sorted((CONFIG_DIR / "scenarios").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_scenario_loads(path):
    assert isinstance(load_scenario(str(path)), Scenario)


def test_default_scenario_is_the_paper_circle():
    s = load_scenario("default")
    assert s.world.ugv.trajectory == "circular"
    assert (s.world.ugv.v_mps, s.world.ugv.w_radps) == (0.5, 0.05)
    assert s == paper_scenario()    # the file documents the built-in defaults, the paper's speed limit apart


def test_degrees_are_converted_at_the_edge():
    s = scenario_from_dict({"world": {"vehicle": {"first_order": {"tilt_max_deg": 10}}}})
    assert s.world.vehicle.first_order.tilt_max_rad == pytest.approx(math.radians(10))


@pytest.mark.parametrize("path", sorted((CONFIG_DIR / "scenarios").glob("*.yaml")), ids=lambda p: p.stem)
def test_the_papers_scenarios_keep_the_ar_drones_horizontal_limit(path):
    vehicle = load_scenario(str(path)).world.vehicle
    assert vehicle.model == "arducopter" and vehicle.horizontal_speed_limit_mps == PAPER_VMAX_XY_MPS == 2.0


def test_campaigns_without_a_scenario_fly_the_papers_limit_and_the_simulator_arducopters_own():
    assert campaign_base(None).world.vehicle.horizontal_speed_limit_mps == PAPER_VMAX_XY_MPS
    assert Scenario().world.vehicle.horizontal_speed_limit_mps == 10.0          # WPNAV_SPEED 1000 cm/s
    first_order = scenario_from_dict({"world": {"vehicle": {"model": "first_order"}}}).world.vehicle
    assert first_order.horizontal_speed_limit_mps == 2.0                       # tum_simulator's


def test_arducopter_parameters_go_by_arducopters_names():
    s = scenario_from_dict({"world": {"vehicle": {"arducopter": {"PSC_JERK_XY": 8, "ANGLE_MAX": 2000}}}})
    assert (s.world.vehicle.arducopter.PSC_JERK_XY, s.world.vehicle.arducopter.ANGLE_MAX) == (8.0, 2000.0)
    with pytest.raises(ScenarioError, match=r"scenario\.world\.vehicle\.arducopter\.PSC_JERK: unknown key"):
        scenario_from_dict({"world": {"vehicle": {"arducopter": {"PSC_JERK": 8}}}})


def test_an_unknown_vehicle_model_is_refused_naming_the_known_ones():
    with pytest.raises(ScenarioError, match=r"model: 'ardrone' is not one of arducopter, first_order"):
        scenario_from_dict({"world": {"vehicle": {"model": "ardrone"}}})
    with pytest.raises(ScenarioError, match=r"scenario\.world\.vehicle\.tau_s: unknown key"):
        scenario_from_dict({"world": {"vehicle": {"tau_s": 0.35}}})       # the first-order lag's key is under first_order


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
