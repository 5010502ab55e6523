"""The lockstep closed loop (sitl_mock.lab.harness): camera schedule, telemetry, and whole flights judged by the truth.

Flights use the `default` companion configuration and the simulator's
defaults; each is one short cycle mission (land 6 s after takeoff) so that a
test takes seconds, not minutes.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config import load_config
from companion.core.cycle_mission import CycleConfig
from companion.core.mission import State
from companion.mavlink.telemetry import interpolate_attitude
from sitl_mock import cli
from sitl_mock.sim.autopilot import Autopilot
from sitl_mock.sim.camera import CameraConfig
from sitl_mock.sim.camera_feed import CameraFeed
from sitl_mock.lab.campaign import CampaignSettings, campaign_jobs, summarize
from sitl_mock.lab.harness import LockstepFlight, TelemetryLink, run_flight, truth_sample
from sitl_mock.lab.scenarios import campaign_base
from sitl_mock.sim.platform import PlatformConfig
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.vehicle import VehicleCommand
from sitl_mock.sim.world import World, WorldConfig

# The paper's own abort threshold (section 3.1): below 0.7 m an error above
# 0.25 m sends the UAV back up, so a touchdown further off than that is one
# the approach should never have finished. The deck is 1.0 m wide: at 0.25 m
# the drone's centre is still 0.25 m inside the edge.
TOUCHDOWN_ERROR_MAX_M = 0.25
ONE_CYCLE = CycleConfig(attempts=1, land_after_s=6.0, land_after="takeoff", rest_s=1.0)
TABLE2_KEYS = {"total_test_time_s", "attempts", "successful_landings", "relocalizations", "max_abs_error_x_m",
               "mae_x_m", "max_abs_error_y_m", "mae_y_m", "first_try_success_rate", "touchdown_error_mean_m",
               "touchdown_error_max_m", "sim_time_s", "wall_time_s", "mae_tracking_x_m", "mae_tracking_y_m",
               "mae_takeoff_x_m", "mae_takeoff_y_m"}


def ugv_scenario(**ugv) -> Scenario:
    return Scenario(world=WorldConfig(ugv=UgvConfig(**ugv)))


@pytest.fixture(scope="module")
def default_config():
    return load_config("default")


@pytest.fixture(scope="module")
def circular_flight(default_config):
    return run_flight(ugv_scenario(trajectory="circular", v_mps=0.5, w_radps=0.05), default_config, ONE_CYCLE,
                      seed=1, max_sim_s=40.0)


def assert_landed_on_deck(result):
    assert [a.outcome for a in result.attempts] == ["touchdown"]
    attempt = result.attempts[0]
    assert attempt.success and attempt.surface == "deck"
    assert attempt.touchdown_error_m < TOUCHDOWN_ERROR_MAX_M
    assert result.ground_touchdowns == 0 and result.crashes == 0


# -- camera schedule and telemetry ----------------------------------------------------------
def test_camera_feed_releases_each_frame_its_latency_after_capture():
    world = World(WorldConfig(ugv=UgvConfig(trajectory="stationary")))
    camera = CameraConfig(latency_s=0.03, noise_std=0.0)
    feed = CameraFeed(camera, PlatformConfig(), seed=0)
    released = []
    for _ in range(120):                                   # 1 s at 120 Hz
        world.step(1 / 120, VehicleCommand(), armed=False)
        released += [(world.t, f) for f in feed.step(world)]
    assert [f.seq for _, f in released] == list(range(len(released)))
    assert 57 <= len(released) <= 59                       # 60 captured, the last ones still in flight
    for t_release, f in released:
        assert f.t_capture_s + camera.latency_s <= t_release + 1e-9 < f.t_capture_s + camera.latency_s + 1 / 120
        assert f.frame.shape == (480, 640, 3)
    captures = np.diff([f.t_capture_s for _, f in released][1:])   # the first capture is at the first step
    assert np.allclose(captures, 1 / 60, atol=1e-6)


def test_the_harness_pairs_a_frame_with_telemetry_by_the_links_own_rule():
    world = World(WorldConfig(ugv=UgvConfig(trajectory="stationary")))
    ap = Autopilot(world)
    link = TelemetryLink(ap)
    for _ in range(60):
        ap.step(1 / 120)
        link.poll(world.t)
    sent = list(link.history.attitudes._items)
    gaps = np.diff([a.t for a in sent])
    assert np.all(gaps <= 1 / 50 + 1 / 120 + 1e-9)                      # 50 Hz, sent on 120 Hz steps
    assert (sent[-1].t - sent[0].t) / len(gaps) == pytest.approx(1 / 50, abs=1 / 120 / len(gaps))
    t_capture = world.t - 0.03                             # the frame that arrives now
    tel = link.history.at(t_capture)
    before = max((a for a in sent if a.t <= t_capture), key=lambda a: a.t)
    after = min((a for a in sent if a.t > t_capture), key=lambda a: a.t)
    expected = interpolate_attitude(before, after, (t_capture - before.t) / (after.t - before.t))
    assert tel.yaw == pytest.approx(expected.yaw) and tel.roll == pytest.approx(expected.roll)
    assert not tel.armed and tel.alt_above_home_m is None  # no home before the first arming, as on the wire
    assert tel.range_m is not None and tel.range_age_s < 0.1 + 1e-9


def test_truth_error_is_platform_minus_uav_in_the_uav_heading_frame():
    world = World(WorldConfig(ugv=UgvConfig(trajectory="stationary")))   # deck centre at (0, 0), top 0.5 m up
    world.truth.p_world = np.array([1.0, 2.0, -4.5])
    world.truth.yaw = math.pi / 2                           # facing east: right is south
    sample = truth_sample(world)
    # The deck is 1 m south and 2 m west: 2 m behind and 1 m to the right.
    assert (sample.error_x, sample.error_y, sample.error_z) == pytest.approx((-2.0, 1.0, 4.0))


# -- whole flights ------------------------------------------------------------------------------
def test_lands_on_a_platform_moving_in_a_straight_line(default_config):
    result = run_flight(ugv_scenario(trajectory="linear", v_mps=0.5), default_config, ONE_CYCLE, seed=1,
                        max_sim_s=40.0)
    assert_landed_on_deck(result)


def test_lands_on_a_platform_moving_in_a_circle(circular_flight):
    assert_landed_on_deck(circular_flight)
    assert circular_flight.relocalizations == 0


def test_the_tracking_error_leaves_out_the_takeoff_climb(circular_flight):
    """NAV_TAKEOFF stops the UAV while the deck drives on, so the climb's error is the larger."""
    r = circular_flight
    assert r.tracking_errors.n > 0 and r.takeoff_errors.n > 0
    assert r.tracking_errors.n + r.takeoff_errors.n == r.errors.n
    assert r.takeoff_errors.mae_x > r.tracking_errors.mae_x


def test_campaign_summary_has_the_table2_keys(circular_flight):
    settings = CampaignSettings("lifelong", cycles=1)
    summary = summarize(settings, campaign_jobs(settings, Scenario()), [circular_flight])
    assert set(summary) == TABLE2_KEYS | {"settings"}
    assert summary["attempts"] == summary["successful_landings"] == 1
    assert summary["settings"]["camera_latency_s"] == CameraConfig().latency_s


class _Blackout:
    """The camera feed with its frames blacked out while `dark` (a video link dropping out)."""

    def __init__(self, feed: CameraFeed):
        self.feed = feed
        self.dark = False

    @property
    def seq(self) -> int:
        return self.feed.seq

    def step(self, world):
        frames = self.feed.step(world)
        return [dataclasses.replace(f, frame=np.zeros_like(f.frame)) for f in frames] if self.dark else frames


def test_losing_the_platform_while_landing_relocalizes_and_lands_on_the_next_attempt(default_config):
    flight = LockstepFlight(ugv_scenario(trajectory="linear", v_mps=0.5), default_config,
                            dataclasses.replace(ONE_CYCLE, attempts=2), seed=2, max_sim_s=60.0)
    flight.feed = blackout = _Blackout(flight.feed)
    dark_until = None
    while not flight.finished:
        flight.step()
        if dark_until is None and flight.state == State.LANDING and flight.world.t > flight.mission.attempts[0].start_t + 2:
            blackout.dark, dark_until = True, flight.world.t + 1.5
        if dark_until is not None and flight.world.t >= dark_until:
            blackout.dark = False
    flight.close()
    result = flight.result()
    assert [a.outcome for a in result.attempts] == ["relocalized", "touchdown"]
    assert result.relocalizations == 1
    assert not result.attempts[0].success and result.attempts[0].surface is None
    assert result.attempts[1].success and result.attempts[1].touchdown_error_m < TOUCHDOWN_ERROR_MAX_M


@pytest.mark.parametrize("follow_s", [3.0, 0.0])
def test_a_deck_lost_at_4_mps_is_found_again_by_following_its_estimate(follow_s):
    # The camera goes dark for 2.5 s while tracking a deck on a line at 4 m/s (ArduCopter's speed limits).
    # Following the estimate, the UAV is over the deck when the frames come back and lands; stopping where
    # it was lost (the paper's re-localization, follow 0), it finds the deck 10 m ahead and loses it again.
    (job,) = campaign_jobs(CampaignSettings("lifelong", controller="default", cycles=1, seed=1, path="linear", vx=4.0,
                                            speed_limits="arducopter"), campaign_base(None))
    config = dataclasses.replace(job.config, mission=dataclasses.replace(job.config.mission, relocalize_follow_s=follow_s))
    flight = LockstepFlight(job.scenario, config, job.cycles, job.seed, max_sim_s=60.0)
    flight.feed = blackout = _Blackout(flight.feed)
    dark_until = None
    while not flight.finished:
        flight.step()
        if dark_until is None and flight.state == State.TRACKING and flight.world.t > 7.5:
            blackout.dark, dark_until = True, flight.world.t + 2.5
        if dark_until is not None and flight.world.t >= dark_until:
            blackout.dark = False
    flight.close()
    result = flight.result()
    assert dark_until is not None
    if follow_s:
        assert result.relocalizations == 1
        assert_landed_on_deck(result)
        assert result.attempts[0].touchdown_error_m < TOUCHDOWN_ERROR_MAX_M
    else:
        assert result.relocalizations >= 2 and not any(a.success for a in result.attempts)


def test_errors_on_a_standing_deck_are_the_ground_truth_offsets(default_config):
    result = run_flight(ugv_scenario(trajectory="stationary"), default_config, ONE_CYCLE, seed=3, max_sim_s=40.0,
                        keep_trace=True)
    assert_landed_on_deck(result)
    # The drone keeps the deck's heading (north), so the heading frame is the world frame.
    for row in result.trace:
        assert row.error_x == pytest.approx(row.ugv_n - row.uav_n, abs=1e-9)
        assert row.error_y == pytest.approx(row.ugv_e - row.uav_e, abs=1e-9)
    assert result.errors.n > 0 and result.errors.mae_x < 0.1 and result.errors.mae_y < 0.1
    assert result.errors.n < len(result.trace)              # the rests on the deck are not counted


def test_follows_a_deck_moving_at_0_7_mps_from_takeoff_to_the_land_signal(default_config):
    # The paper's demanding life-long condition, its 10 s from takeoff to the land signal; the flight
    # stops just after that signal: this is about following, not about the approach. Climbing off the
    # deck, the deck is cut by the image border for the first metres: following it needs its centre
    # from the clipped view, or the UGV runs out of sight.
    cycle = dataclasses.replace(ONE_CYCLE, land_after_s=10.0)
    result = run_flight(ugv_scenario(trajectory="circular", v_mps=0.7, w_radps=0.07), default_config, cycle,
                        seed=1, max_sim_s=cycle.first_takeoff_s + cycle.land_after_s + 1.0)
    assert result.relocalizations == 0
    assert len(result.attempts) == 1                        # the land signal came and was taken


# -- the campaign command -------------------------------------------------------------------
def test_campaign_rejects_an_unknown_controller_in_one_line(capsys):
    assert cli.main(["campaign", "--scenario", "lifelong", "--controller", "no-such-config"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no-such-config" in err


def test_feeding_the_decks_velocity_forward_lands_close_to_its_centre_on_the_fast_circle(default_config):
    """The paper's law lags a turning deck by about a / Ki; with the deck's velocity fed forward the touchdown at
    (0.7 m/s, 0.07 rad/s) stays within the 0.15 m the landing issue sets (measured over 10 attempts, seed 1: 0.082 m
    mean, 0.115 m max; without it, at 0.7 m/s on the 12 m circle: 0.186 m mean, 0.210 m max)."""
    assert default_config.control.feed_forward
    cycles = CycleConfig(attempts=2, land_after_s=10.0, land_after="takeoff", rest_s=1.0)
    result = run_flight(ugv_scenario(trajectory="circular", v_mps=0.7, w_radps=0.07), default_config, cycles, seed=1,
                        max_sim_s=90.0)
    assert result.successful_landings == 2 and result.relocalizations == 0
    assert max(result.touchdown_errors_m) < 0.15
