"""The deck's tags (companion.core.markers) on frames of the simulator's marker deck, and what the pipeline does
with them: the deck's centre, height and heading, false decks ruled out, heading alignment, a landing."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config import load_config
from companion.core.cycle_mission import CycleConfig
from companion.core.detection import DetectionConfig, PlatformDetector
from companion.core.geometry import CameraModel, Geometry
from companion.core.markers import FusedDetector, MarkerConfig, MarkerDetector
from companion.core.pipeline import Observation, Pipeline, Telemetry
from sitl_mock.lab.harness import LockstepFlight
from sitl_mock.sim.camera import CameraConfig, DownwardCamera, GroundDistractor
from sitl_mock.sim.platform import PlatformConfig, PlatformPose
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.world import WorldConfig

DECK_TOP_M = 0.5           # the simulator's deck height
ROLL, PITCH = 0.02, -0.03
YAWS = np.linspace(-math.pi, math.pi, 8, endpoint=False) + 0.1   # the whole circle, the deck's heading


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@pytest.fixture(scope="module")
def camera():
    return DownwardCamera(CameraConfig(), PlatformConfig(markers=True), seed=1)


@pytest.fixture(scope="module")
def tags():
    return MarkerDetector(MarkerConfig(), CameraModel(), 1.0)


def _view(camera, height_m, deck_yaw, offset_m=(0.0, 0.0), distractor=None):
    """A frame from height_m above the deck top, the body offset_m (north, east) from above the deck centre,
    and the truth: the deck centre's pixel."""
    cam = camera if distractor is None else DownwardCamera(CameraConfig(distractor=distractor),
                                                           PlatformConfig(markers=True), seed=1)
    body = (offset_m[0] - 0.15, offset_m[1], -DECK_TOP_M - height_m)      # the camera is 0.15 m ahead
    deck = PlatformPose(0.0, 0.0, deck_yaw)
    return cam.render(body, ROLL, PITCH, 0.0, deck), cam.project(deck.p_world_top, body, ROLL, PITCH, 0.0)


# The large tag (0.30 m) is 13 px wide at 6 m with this 100-degree camera, where it starts to be missed.
@pytest.mark.parametrize("height_m, floor", [(0.3, 7), (1.0, 7), (2.0, 7), (4.0, 7), (5.0, 7), (6.0, 4)])
def test_the_tags_give_the_deck_centre_its_height_and_its_heading_over_the_whole_circle(camera, tags, height_m,
                                                                                          floor):
    geometry = Geometry(CameraModel())
    seen = 0
    for yaw in YAWS:
        frame, truth = _view(camera, height_m, yaw, offset_m=(0.05, -0.03))
        d = tags.detect(frame)
        if d is None:
            continue
        seen += 1
        assert math.dist(d.centroid_px, truth) < 2.5                   # measured at most 1.3 px (0.3-8 m)
        height = geometry.height_of(d.deck_cam_m, ROLL, PITCH)
        assert abs(height - height_m) < 0.1 * height_m                 # measured at most 6 % up to 6 m
        heading = geometry.heading_of(d.centroid_px, d.forward_px, height, ROLL, PITCH)
        assert abs(_wrap(heading - yaw)) < 0.15                        # measured at most 0.07 rad
    assert seen >= floor, f"tags read in only {seen} of {len(YAWS)} headings at {height_m} m"


def test_a_red_tarp_the_size_of_the_deck_is_never_the_deck_when_the_tags_confirm_it(camera, tags):
    colour = PlatformDetector(DetectionConfig())
    fused = FusedDetector(colour, tags)
    tarp = GroundDistractor(north_m=0.0, east_m=1.6, size_m=1.0, color_bgr=(30, 30, 200))   # the deck's red
    for yaw in YAWS[:4]:
        frame, truth = _view(camera, 4.0, yaw, distractor=tarp)
        d = fused.detect(frame)
        assert d is not None and math.dist(d.centroid_px, truth) < 2.5
    # The tarp alone in view (the deck 7 m away, out of the 5.4 m half-width): colour takes it for the deck.
    tarp = dataclasses.replace(tarp, east_m=7.0)
    frame, _ = _view(camera, 4.0, 0.0, offset_m=(0.0, 7.0), distractor=tarp)
    assert colour.detect(frame) is not None
    assert fused.detect(frame) is None and tags.detect(frame) is None


def test_fused_takes_the_colour_blobs_centre_where_the_tags_confirm_it(camera, tags):
    fused = FusedDetector(PlatformDetector(DetectionConfig()), tags)
    frame, truth = _view(camera, 2.0, 0.4)
    d = fused.detect(frame)
    assert d.method == "fused" and d.deck_cam_m is not None and d.forward_px is not None
    assert math.dist(d.centroid_px, truth) < 1.0


def test_marker_settings_are_checked():
    with pytest.raises(ValueError, match="differ"):
        MarkerConfig(large_id=3, small_id=3)
    with pytest.raises(ValueError, match="dictionary"):
        MarkerConfig(dictionary="aruco_4x4")
    with pytest.raises(ValueError, match="mode"):
        DetectionConfig(mode="tags")


def _pipeline(config_name: str, **telemetry) -> tuple[Pipeline, Telemetry]:
    pipeline = Pipeline(load_config(config_name))
    return pipeline, Telemetry(roll=ROLL, pitch=PITCH, p_local=(0.0, 0.0, -4.5), v_local=(0.0, 0.0, 0.0),
                               armed=True, **telemetry)


def test_without_a_rangefinder_the_height_comes_from_the_tags(camera):
    pipeline, tel = _pipeline("markers", range_m=None, alt_above_home_m=None)
    frame, _ = _view(camera, 4.0, 0.3)
    cmd = pipeline.step(Observation(t=0.0, telemetry=tel, frame=frame))
    assert cmd.height is not None and cmd.height.source == "marker"
    assert abs(cmd.height.height_m - 4.0) < 0.4
    assert cmd.measurement is not None


def test_heading_alignment_turns_towards_the_decks_nearest_side_and_the_paper_keeps_its_heading(camera):
    for deck_yaw, sign in ((0.3, 1.0), (-0.3, -1.0), (math.pi / 2 + 0.3, 1.0), (math.pi - 0.3, -1.0)):
        pipeline, tel = _pipeline("markers", range_m=4.0 + 0.0, range_age_s=0.0, alt_above_home_m=4.0,
                                  mode="GUIDED", landed_state=2)
        pipeline.mission.state = pipeline.mission.state.TRACKING
        frame, _ = _view(camera, 4.0, deck_yaw)
        cmd = pipeline.step(Observation(t=0.0, telemetry=tel, frame=frame))
        assert cmd.v_level is not None
        assert math.copysign(1.0, cmd.yaw_rate) == sign and abs(cmd.yaw_rate) > 0.2, (deck_yaw, cmd.yaw_rate)
    assert load_config("paper").control.align_heading is False
    assert load_config("default").control.align_heading is False


def _first_touchdown(config, seed: int = 1):
    scenario = Scenario(world=WorldConfig(ugv=UgvConfig(trajectory="circular", v_mps=0.7, w_radps=0.07),
                                          platform=PlatformConfig(markers=True)))
    cycles = CycleConfig(attempts=1, land_after_s=5.0, land_after="takeoff", rest_s=1.0)
    flight = LockstepFlight(scenario, config, cycles, seed, max_sim_s=45.0)
    try:
        while not flight.world.touchdowns and not flight.finished:
            flight.step()
    finally:
        flight.close()
    assert flight.world.touchdowns, "no touchdown"
    return flight.world.touchdowns[0]


def test_with_its_tags_the_drone_lands_on_a_turning_deck_square_to_it():
    aligned = _first_touchdown(load_config("markers"))
    assert aligned.on_deck and not aligned.crashed
    assert math.hypot(*aligned.offset_deck_m) < 0.25
    quarter = math.pi / 2
    assert abs((aligned.yaw_from_deck_rad + quarter / 2) % quarter - quarter / 2) < 0.1
    # Without alignment the deck turns under a drone that keeps its heading (0.07 rad/s, some 17 s from the take-off to contact).
    fixed = _first_touchdown(dataclasses.replace(load_config("markers"), control=dataclasses.replace(
        load_config("markers").control, align_heading=False)))
    assert abs((fixed.yaw_from_deck_rad + quarter / 2) % quarter - quarter / 2) > 0.3
