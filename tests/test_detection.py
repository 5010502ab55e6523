import math

import cv2
import numpy as np
import pytest

from companion.config import ConfigError, build
from companion.core.detection import CENTROIDS, METHODS, DetectionConfig, PlatformDetector
from sitl_mock.sim.camera import CameraConfig, DownwardCamera, GroundDistractor
from sitl_mock.sim.platform import PlatformConfig, PlatformPose

DECK = PlatformPose(north=10.0, east=-4.0, yaw=0.4)
NO_DECK = PlatformPose(north=900.0, east=900.0, yaw=0.0)
DECK_BGR = PlatformConfig().color_bgr
F_PX = CameraConfig().focal_px


@pytest.fixture(scope="module")
def grass_cam():
    return DownwardCamera(CameraConfig(), seed=5)


@pytest.fixture(scope="module")
def asphalt_cam():
    return DownwardCamera(CameraConfig(ground_texture="asphalt"), seed=5)


def above_deck(height_m, offset_ne_m=(0.0, 0.0)):
    """Body position height_m above the deck top, the camera (0.15 m ahead of the body, nose north) over deck + offset."""
    return np.array([DECK.north + offset_ne_m[0] - 0.15, DECK.east + offset_ne_m[1], -DECK.height_m - height_m])


def render_and_truth(cam, p_body, roll, pitch, yaw, pose=DECK):
    img = cam.render(p_body, roll, pitch, yaw, pose)
    return img, np.array(cam.project(pose.p_world_top, p_body, roll, pitch, yaw))


def error_px(detection, truth):
    return float(np.hypot(*(np.array(detection.centroid_px) - truth)))


def expected_area_px(height_m):
    return (F_PX * 1.0 / height_m) ** 2


# ---- accuracy -----------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("centroid", CENTROIDS)
def test_level_frame_centroid_within_a_pixel(grass_cam, method, centroid):
    img, truth = render_and_truth(grass_cam, above_deck(3.0, (0.3, -0.5)), 0.0, 0.0, 0.0)
    d = PlatformDetector(DetectionConfig(method=method, centroid=centroid)).detect(img)
    assert d is not None and not d.clipped and d.method == method
    assert error_px(d, truth) < 1.0
    assert d.area_px == pytest.approx(expected_area_px(3.0), rel=0.05)
    assert 0.8 < d.confidence <= 1.0


@pytest.mark.parametrize("method", METHODS)
def test_corners_match_projection_clockwise_from_top_left(asphalt_cam, method):
    p_body, att = above_deck(2.0, (0.2, 0.1)), (0.05, -0.08, 0.3)
    img, _ = render_and_truth(asphalt_cam, p_body, *att)
    d = PlatformDetector(DetectionConfig(method=method)).detect(img)
    corners = np.array(d.corners_px)
    truth = np.array([asphalt_cam.project(p, p_body, *att) for p in DECK.corners_world(1.0)])
    for c in corners:
        assert np.min(np.hypot(*(truth - c).T)) < 1.0
    assert np.argmin(corners.sum(axis=1)) == 0
    edges = np.roll(corners, -1, axis=0) - corners
    turns = edges[:, 0] * np.roll(edges[:, 1], -1) - edges[:, 1] * np.roll(edges[:, 0], -1)
    assert np.all(turns > 0)  # clockwise on screen, with v pointing down


@pytest.mark.parametrize("method", METHODS)
def test_tilted_frame_diagonals_within_two_pixels(grass_cam, method):
    att = (math.radians(10), math.radians(10), math.radians(30))
    img, truth = render_and_truth(grass_cam, above_deck(3.0, (-0.4, 0.6)), *att)
    d = PlatformDetector(DetectionConfig(method=method, centroid="diagonals")).detect(img)
    assert d is not None and not d.clipped
    assert error_px(d, truth) < 2.0


@pytest.mark.parametrize("method", METHODS)
def test_moments_are_biased_under_perspective_diagonals_are_not(grass_cam, method):
    # Low and tilted: the deck spans ~half the image, seen obliquely, so its
    # image's area centre is far from the image of its centre.
    att = (math.radians(10), math.radians(10), math.radians(30))
    img, truth = render_and_truth(grass_cam, above_deck(1.0, (-0.2, 0.2)), *att)
    diagonals = PlatformDetector(DetectionConfig(method=method, centroid="diagonals")).detect(img)
    moments = PlatformDetector(DetectionConfig(method=method, centroid="moments")).detect(img)
    assert not diagonals.clipped and not moments.clipped
    assert error_px(diagonals, truth) < 1.5
    assert error_px(moments, truth) > 10.0
    assert error_px(moments, truth) > 4.0 * error_px(diagonals, truth)


def test_shaded_sides_are_not_part_of_the_deck(grass_cam):
    # Off to the side and low, a box side face shows next to the top.
    att = (0.0, 0.0, 0.0)
    img, truth = render_and_truth(grass_cam, above_deck(2.5, (1.3, 0.0)), *att)
    kept = PlatformDetector().detect(img)
    all_red = PlatformDetector(DetectionConfig(split_shaded_sides=False)).detect(img)
    assert error_px(kept, truth) < 1.0
    assert all_red is None or error_px(all_red, truth) > 3.0


# ---- clipped and missing decks ----------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_platform_cut_by_border_is_flagged_clipped(grass_cam, method):
    # 2 m up the image spans +-2.4 m across; the deck 2.2 m to the right (east) is cut by the border.
    img, truth = render_and_truth(grass_cam, above_deck(2.0, (0.0, -2.2)), 0.0, 0.0, 0.0)
    assert 600.0 < truth[0] < 640.0
    d = PlatformDetector(DetectionConfig(method=method)).detect(img)
    assert d is not None and d.clipped
    assert d.confidence <= DetectionConfig().clipped_confidence_scale
    assert d.area_px < expected_area_px(2.0)
    assert len(d.corners_px) == 4


def test_deck_filling_the_frame_is_not_detected(grass_cam):
    img, _ = render_and_truth(grass_cam, above_deck(0.15), 0.0, 0.0, 0.0)
    assert PlatformDetector().detect(img) is None


@pytest.mark.parametrize("cam_name", ["grass_cam", "asphalt_cam"])
@pytest.mark.parametrize("method", METHODS)
def test_no_platform_gives_none(request, cam_name, method):
    cam = request.getfixturevalue(cam_name)
    img = cam.render(above_deck(3.0), 0.1, -0.05, 0.7, NO_DECK)
    assert PlatformDetector(DetectionConfig(method=method)).detect(img) is None


@pytest.mark.parametrize(
    "frame",
    [
        np.full((480, 640, 3), (40, 140, 50), np.uint8),  # green
        np.full((480, 640, 3), 128, np.uint8),  # grey
        np.zeros((480, 640, 3), np.uint8),  # black
        np.full((480, 640, 3), DECK_BGR, np.uint8),  # all red: the deck too close to say where its centre is
        np.full((3, 3, 3), DECK_BGR, np.uint8),  # tiny
        np.zeros((0, 0, 3), np.uint8),
        np.zeros((480, 640), np.uint8),  # not BGR
        np.zeros((480, 640, 3), np.float32),
    ],
)
@pytest.mark.parametrize("method", METHODS)
def test_weird_frames_give_none(frame, method):
    assert PlatformDetector(DetectionConfig(method=method)).detect(frame) is None


def test_a_view_all_red_in_two_levels_still_gives_the_top_it_shows():
    # Low beside the deck: its top on the left touching three borders, its shaded side filling the rest. Every
    # pixel is the deck's red, yet this is no deck too close to see (a view all red of one level is: above).
    frame = np.full((480, 640, 3), [round(0.7 * c) for c in DECK_BGR], np.uint8)
    frame[:, :400] = DECK_BGR
    found = PlatformDetector(DetectionConfig()).detect(frame)
    assert found is not None and found.clipped
    assert found.centroid_px == pytest.approx((199.5, 239.5), abs=2.0)


# ---- shape and size rejection ---------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_wrong_sized_blob_rejected_given_expected_area(grass_cam, method):
    img, truth = render_and_truth(grass_cam, above_deck(3.0), 0.0, 0.0, 0.0)
    detector = PlatformDetector(DetectionConfig(method=method))
    assert error_px(detector.detect(img, expected_area_px=expected_area_px(3.0)), truth) < 1.0
    # The caller thinks it is at 1 m (9x the area) or 9 m (1/9): not the deck it is looking for.
    assert detector.detect(img, expected_area_px=expected_area_px(1.0)) is None
    assert detector.detect(img, expected_area_px=expected_area_px(9.0)) is None


@pytest.mark.parametrize("method", METHODS)
def test_expected_area_picks_deck_over_red_tarp(method):
    # A 1.4 m red square on the ground beside the deck, larger in the image than the 1 m deck.
    tarp = GroundDistractor(north_m=DECK.north + 1.6, east_m=DECK.east, size_m=1.4, yaw_rad=0.2)
    cam = DownwardCamera(CameraConfig(distractor=tarp), seed=5)
    img, truth = render_and_truth(cam, above_deck(3.0, (0.8, 0.0)), 0.0, 0.0, 0.0)
    detector = PlatformDetector(DetectionConfig(method=method))
    assert error_px(detector.detect(img, expected_area_px=expected_area_px(3.0)), truth) < 1.0
    assert error_px(detector.detect(img), truth) > 50.0  # blind, the larger square wins


def _deck_beside_tarp(size_m, aspect, turn_rad, gap_m, height_m):
    """A frame of the deck with a tarp of its red on the ground to its right, gap_m from its side (negative:
    reaching under it), turned turn_rad from the deck; and the deck centre's true pixel."""
    right = np.array([-math.sin(DECK.yaw), math.cos(DECK.yaw)])
    centre = np.array([DECK.north, DECK.east]) + right * (0.5 + gap_m + size_m * aspect / 2)
    tarp = GroundDistractor(float(centre[0]), float(centre[1]), size_m=size_m, yaw_rad=DECK.yaw + turn_rad,
                            color_bgr=DECK_BGR, aspect=aspect)
    return render_and_truth(DownwardCamera(CameraConfig(distractor=tarp), seed=5), above_deck(height_m), 0.0, 0.0, 0.0)


# Measured (3 and 5 m): 0.3-3.9 px with the cut, none without it.
@pytest.mark.parametrize("size_m, aspect, turn_rad, gap_m", [(2.0, 1.0, 0.0, 0.0), (2.0, 1.0, 0.3, 0.1),
                                                             (1.0, 2.0, 0.3, 0.0), (1.0, 2.0, 0.3, -0.1)])
@pytest.mark.parametrize("height_m", [3.0, 5.0])
def test_a_deck_joined_to_a_tarp_of_its_red_is_cut_from_it(size_m, aspect, turn_rad, gap_m, height_m):
    img, truth = _deck_beside_tarp(size_m, aspect, turn_rad, gap_m, height_m)
    area = expected_area_px(height_m)
    assert PlatformDetector(DetectionConfig(separate_merged=False)).detect(img, expected_area_px=area) is None
    found = PlatformDetector().detect(img, expected_area_px=area)
    assert found is not None and not found.clipped
    assert error_px(found, truth) < 6.0


@pytest.mark.parametrize("size_m, aspect, turn_rad, gap_m", [(2.0, 1.0, 0.0, -0.2), (2.0, 1.0, 0.3, -0.2),
                                                             (1.0, 2.0, 0.0, 0.0)])
def test_a_deck_that_cannot_be_cut_from_a_tarp_gives_no_centre_rather_than_a_wrong_one(size_m, aspect, turn_rad,
                                                                                          gap_m):
    # The tarp reaches far under the deck, or lies flush with it: no cut leaves a confident deck.
    img, truth = _deck_beside_tarp(size_m, aspect, turn_rad, gap_m, 3.0)
    found = PlatformDetector().detect(img, expected_area_px=expected_area_px(3.0))
    assert found is None or error_px(found, truth) < 6.0


@pytest.mark.parametrize(
    "draw",
    [
        lambda img: cv2.rectangle(img, (200, 200), (420, 260), DECK_BGR, cv2.FILLED),  # long rectangle
        lambda img: cv2.circle(img, (320, 240), 60, DECK_BGR, cv2.FILLED),
        lambda img: cv2.fillConvexPoly(img, np.array([[320, 170], [450, 240], [320, 310], [190, 240]]), DECK_BGR),  # rhombus
        lambda img: cv2.fillPoly(img, [np.array([[200, 150], [400, 150], [400, 230], [280, 230], [280, 350], [200, 350]])], DECK_BGR),  # L
    ],
    ids=["rectangle", "circle", "rhombus", "L"],
)
@pytest.mark.parametrize("method", METHODS)
def test_non_square_red_shapes_rejected(grass_cam, draw, method):
    img = grass_cam.render(above_deck(3.0), 0.0, 0.0, 0.0, NO_DECK)
    draw(img)
    assert PlatformDetector(DetectionConfig(method=method)).detect(img) is None


@pytest.mark.parametrize("hue_low_max, hue_high_min, sat_min, val_min",
                         [(10, 170, 120, 50), (20, 160, 0, 0), (0, 180, 120, 50), (10, 165, 120, 50), (0, 179, 1, 1)])
def test_red_mask_is_the_hue_saturation_value_threshold_on_every_colour(hue_low_max, hue_high_min, sat_min, val_min):
    """Every 8-bit BGR colour once: the mask (folded about a whole hue when the window is symmetric about one,
    else two ranges) is exactly hue <= hue_low_max or >= hue_high_min, with saturation and value at their minima."""
    levels = np.arange(256, dtype=np.uint8)
    colours = np.stack(np.meshgrid(levels, levels, levels, indexing="ij"), -1).reshape(4096, 4096, 3)
    config = DetectionConfig(hue_low_max=hue_low_max, hue_high_min=hue_high_min, sat_min=sat_min, val_min=val_min)
    hue, sat, val = np.moveaxis(cv2.cvtColor(colours, cv2.COLOR_BGR2HSV), -1, 0)
    red = ((hue <= hue_low_max) | (hue >= hue_high_min)) & (sat >= sat_min) & (val >= val_min)
    assert np.array_equal(PlatformDetector(config).red_mask(colours) > 0, red)


# ---- configuration ----------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"method": "sift"}, "method"),
        ({"centroid": "middle"}, "centroid"),
        ({"hue_low_max": 200}, "hue_low_max"),
        ({"hue_high_min": 5}, "hue_high_min"),
        ({"sat_min": 300}, "sat_min"),
        ({"blur_kernel_px": 4}, "blur_kernel_px"),
        ({"canny_high": 10.0}, "canny_high"),
        ({"area_tolerance": 1.0}, "area_tolerance"),
        ({"max_side_ratio": 0.5}, "max_side_ratio"),
        ({"min_area_px": 2.5}, "min_area_px"),
        ({"require_convex": 1}, "require_convex"),
        ({"separate_min_confidence": 1.5}, "separate_min_confidence"),
        ({"separate_min_depth": 0.0}, "separate_min_depth"),
    ],
)
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DetectionConfig(**kwargs)


def test_config_builds_from_yaml_style_mapping():
    c = build(DetectionConfig, {"method": "hough", "centroid": "moments", "hough_theta_deg": 2.0}, "detection")
    assert c.method == "hough" and c.hough_theta_rad == pytest.approx(math.radians(2.0))
    with pytest.raises(ConfigError, match="detection: method"):
        build(DetectionConfig, {"method": "blob"}, "detection")
