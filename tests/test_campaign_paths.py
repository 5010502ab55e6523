"""Campaigns beyond the paper (sitl_mock.lab.campaign): every UGV path in both scenarios, wind, speed limits.

The settings are checked before anything flies; the closed-loop flights are
one life-long attempt each (land signal 10 s after the takeoff) at or below
the paper's 0.5 m/s, on paths short enough that their corners and reversals
come within the flight.
"""
from __future__ import annotations

import dataclasses
import math

import pytest

from sitl_mock import cli
from sitl_mock.lab.campaign import CampaignSettings, campaign_jobs, campaign_settings_dict, same_start_boxes
from sitl_mock.lab.harness import run_flight
from sitl_mock.lab.scenarios import PAPER_VMAX_XY_MPS, paper_scenario, with_wind
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.vehicle import ArduCopterConfig



def only_job(settings: CampaignSettings, base: Scenario | None = None):
    (job,) = campaign_jobs(settings, base or paper_scenario())
    return job


# -- the settings -------------------------------------------------------------------------------
@pytest.mark.parametrize("changes, words", [
    (dict(path="linear", wz=0.1), "linear path has no yaw rate"),
    (dict(path="circular", wz=0.0), "yaw rate other than 0"),
    (dict(path="square", wz=0.0), "yaw rate other than 0"),
    (dict(wz=0.0), "yaw rate other than 0"),                           # lifelong: the paper's circle
    (dict(path="random", wz=-0.1), "largest yaw rate"),
    (dict(path="circular", square_side_m=5.0), "square path only"),
    (dict(path="square", back_and_forth_m=5.0), "back_and_forth path only"),
    (dict(path="linear", random_segment_max_s=5.0), "random path only"),
    (dict(path="square", square_side_m=0.0), "above 0"),
    (dict(path="spiral"), "not one of linear, circular"),
    (dict(vx=0.0), "above 0"),
    (dict(vx=-1.0), "above 0"),
    (dict(wind_from_deg=90.0), "give the wind's speed"),
    (dict(wind_mps=-1.0), ">= 0"),
    (dict(gust_std_mps=-0.5), ">= 0"),
    (dict(speed_limits="px4"), "not one of paper, arducopter"),
])
def test_a_bad_combination_is_refused_with_its_reason(changes, words):
    with pytest.raises(ValueError, match=words):
        CampaignSettings("lifelong", **changes)


def test_same_start_refuses_path_parameters_without_the_path():
    with pytest.raises(ValueError, match="square path only"):
        CampaignSettings("same-start", square_side_m=5.0)


def test_arducopters_speed_limits_need_the_arducopter_vehicle_model():
    base = paper_scenario()
    first_order = dataclasses.replace(base, world=dataclasses.replace(
        base.world, vehicle=dataclasses.replace(base.world.vehicle, model="first_order")))
    with pytest.raises(ValueError, match="no WPNAV_SPEED"):
        campaign_jobs(CampaignSettings("lifelong", speed_limits="arducopter"), first_order)


def test_the_cli_names_a_bad_combination_in_one_line(capsys):
    assert cli.main(["campaign", "--scenario", "same-start", "--path", "linear", "--wz", "0.1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "linear path has no yaw rate" in err


@pytest.mark.parametrize("option", ["--square-side", "--back-and-forth-leg", "--random-segment", "--wind", "--gust"])
def test_the_cli_refuses_a_negative_length_speed_or_time(option, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.build_parser().parse_args(["campaign", "--scenario", "lifelong", option, "-1"])
    assert exit_.value.code == 2 and option in capsys.readouterr().err


def test_the_cli_options_reach_the_flight():
    args = cli.build_parser().parse_args([
        "campaign", "--scenario", "lifelong", "--path", "square", "--vx", "1.0", "--wz", "0.2", "--square-side", "8",
        "--wind", "3", "--wind-from", "225", "--gust", "1", "--speed-limits", "arducopter"])
    settings = CampaignSettings(
        "lifelong", vx=args.vx, wz=args.wz, path=args.path, square_side_m=args.square_side_m,
        wind_mps=args.wind_mps, wind_from_deg=args.wind_from_deg, gust_std_mps=args.gust_std_mps,
        speed_limits=args.speed_limits)
    job = only_job(settings)
    ugv, wind, vehicle = job.scenario.world.ugv, job.scenario.world.wind, job.scenario.world.vehicle
    assert (ugv.trajectory, ugv.v_mps, ugv.w_radps, ugv.square_side_m) == ("square", 1.0, 0.2, 8.0)
    # From the south-west (225 deg): it blows towards the north-east.
    assert wind.north_mps == pytest.approx(3.0 / math.sqrt(2)) and wind.east_mps == pytest.approx(3.0 / math.sqrt(2))
    assert wind.gust_std_mps == 1.0
    wpnav_mps = ArduCopterConfig().WPNAV_SPEED / 100.0
    assert vehicle.horizontal_speed_limit_mps == wpnav_mps
    assert job.config.control.v_max_mps == wpnav_mps          # the companion may command what the airframe flies
    assert "square" in job.slug and "side8" in job.slug and "arducopter-limits" in job.slug


def test_the_papers_speed_limit_is_the_ar_drones_for_vehicle_and_companion():
    job = only_job(CampaignSettings("lifelong", speed_limits="paper"), Scenario())   # the simulator's own: WPNAV
    assert job.scenario.world.vehicle.horizontal_speed_limit_mps == PAPER_VMAX_XY_MPS
    assert job.config.control.v_max_mps == PAPER_VMAX_XY_MPS


def test_without_options_a_campaign_flies_the_papers_circle_in_calm_air():
    job = only_job(CampaignSettings("lifelong"))
    ugv, wind = job.scenario.world.ugv, job.scenario.world.wind
    assert (ugv.trajectory, ugv.v_mps, ugv.w_radps) == ("circular", 0.5, 0.05)
    assert (wind.north_mps, wind.east_mps, wind.gust_std_mps) == (0.0, 0.0, 0.0)
    assert job.scenario.world.vehicle.horizontal_speed_limit_mps == PAPER_VMAX_XY_MPS


def test_same_start_flies_the_one_path_asked_for_with_and_without_prediction():
    boxes = same_start_boxes(CampaignSettings("same-start", path="back_and_forth", vx=0.8))
    assert boxes == [("back_and_forth", 0.8, 0.05, True), ("back_and_forth", 0.8, 0.05, False)]
    jobs = campaign_jobs(CampaignSettings("same-start", path="linear", runs=2), paper_scenario())
    assert {j.scenario.world.ugv.trajectory for j in jobs} == {"linear"} and len(jobs) == 4
    assert len({j.slug for j in jobs}) == 4


def test_the_summary_names_the_path_its_parameters_and_the_limits():
    settings = CampaignSettings("lifelong", path="random", vx=1.0, wz=0.2, random_segment_max_s=4.0,
                                speed_limits="arducopter", wind_mps=2.0)
    out = campaign_settings_dict(settings, campaign_jobs(settings, paper_scenario()))
    assert (out["path"], out["vx"], out["wz"], out["random_segment_max_s"]) == ("random", 1.0, 0.2, 4.0)
    assert out["speed_limits"] == "arducopter" and out["vehicle_vmax_xy_mps"] == out["companion_v_max_mps"] > 2.0
    assert out["wind_mps"] == [pytest.approx(-2.0), pytest.approx(0.0)]     # from the north


def test_with_wind_keeps_what_it_is_not_given():
    base = with_wind(Scenario(), 2.0, 90.0, 0.5)
    assert base.world.wind.east_mps == pytest.approx(-2.0) and base.world.wind.north_mps == pytest.approx(0.0)
    assert with_wind(base, None, gust_std_mps=0.0).world.wind.east_mps == pytest.approx(-2.0)
    assert with_wind(base, 1.0).world.wind.gust_std_mps == 0.5


# -- one flight per path --------------------------------------------------------------------------
# Each lands on the deck (success: on it when disarmed, no ground touchdown, no crash). How close to its centre
# is the benchmark's business (docs/beyond_paper.md): a corner or a reversal during the 12 s descent costs
# accuracy (the square below touches down 0.39 m off centre, seed 1) or the landing (back-and-forth with 3 m
# legs re-localized at 0.5 and at 0.3 m/s, its reversal in the final metre), and the tracking law is not this
# file's to tune.
@pytest.mark.parametrize("path_settings", [
    dict(path="linear", vx=0.5),
    dict(path="square", vx=0.5, wz=0.3, square_side_m=4.0),        # corners 8-14 s and 22-28 s after the start
    dict(path="back_and_forth", vx=0.5, back_and_forth_m=6.0),     # reverses 12 s after the start: descending
    dict(path="random", vx=0.5, wz=0.1, random_segment_max_s=5.0),
], ids=lambda s: s["path"])
def test_a_lifelong_attempt_on_each_path_lands_on_the_deck(path_settings):
    job = only_job(CampaignSettings("lifelong", cycles=1, **path_settings))
    result = run_flight(job.scenario, job.config, job.cycles, job.seed, job.max_sim_s)
    assert [a.outcome for a in result.attempts] == ["touchdown"]
    attempt = result.attempts[0]
    assert attempt.success and attempt.surface == "deck"
    assert result.ground_touchdowns == 0 and result.crashes == 0 and result.relocalizations == 0


def test_a_square_corner_during_the_descent_lands_on_the_deck_because_the_descent_waits():
    # Issue 10's square at 1.0 m/s (side 10 m, corners turned at 0.2 rad/s), ArduCopter's limits, seed 1: the land
    # signal comes at a corner; the deck stops, turns and speeds up again with the UAV 1.5 m above it. Descending at
    # the law's rate ran the UAV 0.57 m off the centre, over the deck's edge: the final descent read the ground and
    # re-localized. The gated descent (default) holds until the error is closed and lands.
    settings = CampaignSettings("lifelong", cycles=1, path="square", vx=1.0, wz=0.2, square_side_m=10.0,
                                speed_limits="arducopter")
    job = only_job(settings)
    outcomes = {}
    for name, gate in (("gated", job.config.control),
                       ("ungated", dataclasses.replace(job.config.control, descent_full_error_m=math.inf,
                                                       descent_hold_error_m=math.inf))):
        config = dataclasses.replace(job.config, control=gate)
        outcomes[name] = run_flight(job.scenario, config, job.cycles, job.seed, 45.0)
    gated, ungated = outcomes["gated"], outcomes["ungated"]
    assert gated.attempts[0].success and gated.attempts[0].surface == "deck" and gated.relocalizations == 0
    assert ungated.relocalizations >= 1 and not ungated.attempts[0].success


def test_at_4_mps_both_takeoffs_keep_the_deck_and_both_attempts_land():
    # Issue 10's 4.0 m/s line (ArduCopter's limits), seed 1: the first takeoff while the UGV speeds up from rest
    # (0.5 m/s^2), the second from the deck at 4 m/s. Each time ArduCopter stops the UAV after the lift-off and
    # the deck drives on; the deck's estimate, kept on the deck (prediction.ride_deck), brings it back in view.
    # (Without ride_deck or gate_reset_s, seeds 1-3 re-localized in 3 of 6 such flights; tests/test_prediction.py
    # holds the mechanisms.)
    job = only_job(CampaignSettings("lifelong", cycles=2, path="linear", vx=4.0, speed_limits="arducopter"))
    result = run_flight(job.scenario, job.config, job.cycles, job.seed, 70.0)
    assert [a.outcome for a in result.attempts] == ["touchdown", "touchdown"]
    assert all(a.success and a.surface == "deck" for a in result.attempts)
    assert result.relocalizations == 0
