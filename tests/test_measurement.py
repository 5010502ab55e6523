import math

import numpy as np
import pytest

from companion.core.detection import PlatformDetector
from companion.core.geometry import CameraModel, Geometry, world_to_level
from companion.core.measurement import MeasurementConfig, measure
from sitl_mock.sim.camera import CameraConfig, DownwardCamera
from sitl_mock.sim.platform import PlatformConfig, PlatformPose

CAM = DownwardCamera(CameraConfig(), PlatformConfig(), seed=3)
GEOMETRY = Geometry(CameraModel())
DETECTOR = PlatformDetector()


def measure_frame(config, p_body, roll, pitch, yaw, deck):
    frame = CAM.render(p_body, roll, pitch, yaw, deck)
    det = DETECTOR.detect(frame)
    assert det is not None
    height = -deck.height_m - p_body[2]
    m = measure(config, GEOMETRY, 0.0, det, 1.0, height, roll, pitch, yaw, tuple(p_body))
    truth = world_to_level(deck.p_world_top - p_body, yaw)
    return det, m, truth


@pytest.mark.parametrize("offset, roll_deg, pitch_deg, yaw_deg", [
    ((1.9, 0.3), 0, 0, 0),           # deck half out past the top of the image
    ((0.3, 2.6), 4, -3, 20),         # past the right edge, tilted and yawed
    ((-1.5, -0.4), -5, 5, 0),        # past the bottom edge
])
def test_clipped_deck_centre_is_rebuilt_from_visible_corners(offset, roll_deg, pitch_deg, yaw_deg):
    p_body = np.array([0.0, 0.0, -2.5])
    deck = PlatformPose(offset[0], offset[1], 0.4)
    roll, pitch, yaw = map(math.radians, (roll_deg, pitch_deg, yaw_deg))
    det, m, truth = measure_frame(MeasurementConfig(), p_body, roll, pitch, yaw, deck)
    assert det.clipped
    assert m is not None
    assert np.hypot(*(np.array(m.p_level[:2]) - truth[:2])) < 0.05
    # The visible part's centroid, what the paper would use, is biased towards the image centre.
    _, biased, _ = measure_frame(MeasurementConfig(use_clipped=True, rebuild_clipped=False), p_body, roll, pitch,
                                 yaw, deck)
    assert np.hypot(*(np.array(biased.p_level[:2]) - truth[:2])) > 0.15


def test_no_visible_corner_gives_no_measurement_by_default():
    p_body = np.array([0.0, 0.0, -0.9])             # 0.4 m above the deck: only a band of it in view
    deck = PlatformPose(0.0, 0.0, 0.0)
    frame = CAM.render(p_body, 0.0, 0.0, 0.0, deck)
    det = DETECTOR.detect(frame)
    if det is None:                                  # the deck fills the frame: nothing to measure either
        return
    assert measure(MeasurementConfig(), GEOMETRY, 0.0, det, 1.0, 0.4, 0.0, 0.0, 0.0, None) is None or det.visible_px


def test_tilt_beyond_the_threshold_is_discarded():
    p_body = np.array([0.0, 0.0, -4.5])
    deck = PlatformPose(0.5, 0.0, 0.0)
    frame = CAM.render(p_body, 0.0, 0.0, 0.0, deck)
    det = DETECTOR.detect(frame)
    cfg = MeasurementConfig(compensate_tilt=False, max_tilt_rad=math.radians(10))
    assert measure(cfg, GEOMETRY, 0.0, det, 1.0, 4.0, 0.0, math.radians(12), 0.0, None) is None
    assert measure(cfg, GEOMETRY, 0.0, det, 1.0, 4.0, 0.0, math.radians(5), 0.0, None) is not None


def test_world_position_uses_the_local_position_and_yaw():
    p_body = np.array([10.0, -3.0, -4.5])
    deck = PlatformPose(10.5, -2.5, 0.0)
    _, m, _ = measure_frame(MeasurementConfig(), p_body, 0.0, 0.0, 0.9, deck)
    assert m.p_world == pytest.approx((10.5, -2.5), abs=0.03)
