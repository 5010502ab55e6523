"""The deck detector on frames from a second, independent renderer (sitl_mock.lab.raycast_frames): a ray-cast
camera with its own colours, lighting, Bayer sensor and JPEG, so that the detector is not tuned to how
sitl_mock draws decks. The bench (`python -m sitl_mock.lab.raycast_frames`) prints every cell."""
import math

import cv2
import numpy as np
import pytest

from companion.core.detection import DetectionConfig
from companion.core.geometry import Geometry
from sitl_mock.lab import raycast_frames as rf


def test_the_renderer_puts_the_deck_where_its_truth_says():
    cell = rf.Cell(yaw_rel_deg=20.0, border="none", jpeg_quality=0, tilt_deg=3.0)
    rng = np.random.default_rng(3)
    scene = rf.random_scene(cell, rng, 3)
    hsv = cv2.cvtColor(rf.render(scene, rng), cv2.COLOR_BGR2HSV)
    red = cv2.inRange(hsv, (0, 120, 50), (10, 255, 255)) | cv2.inRange(hsv, (170, 120, 50), (179, 255, 255))
    m = cv2.moments(red, binaryImage=True)
    expected = Geometry(rf.camera_model()).expected_area_px(cell.height_m, rf.DECK_M)
    assert m["m00"] == pytest.approx(expected, rel=0.1)            # tilt and perspective change it a little
    # The mask's centroid is the projected centre's to within perspective (under 1 px at 4 m).
    assert math.dist((m["m10"] / m["m00"], m["m01"] / m["m00"]), scene.truth_px()) < 1.0


@pytest.mark.parametrize("cell", [
    rf.HOVER,                                                       # the miss: axis-aligned, light border, no sides, JPEG
    rf.Cell(yaw_rel_deg=90.0),
    rf.Cell(exposure=0.6, jpeg_quality=50),                          # a ring of edge pixels can split from the top here
    rf.Cell(yaw_rel_deg=30.0, border="dark", deck_height_m=0.5, tilt_deg=3.0),
    rf.Cell(height_m=1.5, border="none"),
], ids=lambda c: c.label())
def test_the_detector_finds_the_deck_on_another_renderers_frames(cell):
    s = rf.score(cell, n=8, seed=1, detection=DetectionConfig())
    assert s.detected >= 7, f"{cell.label()}: {s.detected}/8 detected"
    assert s.p95_px < 1.5
