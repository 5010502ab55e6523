import math

import numpy as np
import pytest

from companion.core.geometry import CameraModel, Geometry, level_to_world, rot_level_body, world_to_level
from sitl_mock.sim.camera import CameraConfig, DownwardCamera
from sitl_mock.sim.frames import rot_world_body
from sitl_mock.sim.platform import PlatformConfig

SIM_CAMERA = DownwardCamera(CameraConfig(noise_std=0.0), PlatformConfig())
GEOMETRY = Geometry(CameraModel())


def truth_level(p_point: np.ndarray, p_body: np.ndarray, yaw: float) -> np.ndarray:
    return world_to_level(p_point - p_body, yaw)


@pytest.mark.parametrize("roll_deg, pitch_deg, yaw_deg", [(0, 0, 0), (0, 0, 40), (8, -6, 30), (-10, 10, -120)])
@pytest.mark.parametrize("offset", [(0.0, 0.0), (1.2, -0.7), (-2.0, 1.5)])
def test_back_projection_round_trip_with_tilt_compensation(roll_deg, pitch_deg, yaw_deg, offset):
    roll, pitch, yaw = map(math.radians, (roll_deg, pitch_deg, yaw_deg))
    p_body = np.array([3.0, -2.0, -4.5])
    p_deck = np.array([3.0 + offset[0], -2.0 + offset[1], -0.5])
    uv = SIM_CAMERA.project(p_deck, p_body, roll, pitch, yaw)
    height = p_deck[2] - p_body[2]
    p_level = GEOMETRY.platform_level(uv, height, roll, pitch, compensate_tilt=True)
    assert np.allclose(p_level, truth_level(p_deck, p_body, yaw), atol=1e-6)


def test_paper_route_is_exact_level_and_biased_when_tilted():
    p_body, p_deck = np.array([0.0, 0.0, -4.5]), np.array([0.5, 0.3, -0.5])
    uv = SIM_CAMERA.project(p_deck, p_body, 0.0, 0.0, 0.0)
    level = GEOMETRY.platform_level(uv, 4.0, 0.0, 0.0, compensate_tilt=False)
    assert np.allclose(level[:2], [0.5, 0.3], atol=1e-6)
    pitch = math.radians(8)
    uv = SIM_CAMERA.project(p_deck, p_body, 0.0, pitch, 0.0)
    tilted = GEOMETRY.platform_level(uv, 4.0, 0.0, pitch, compensate_tilt=False)
    assert abs(tilted[0] - 0.5) > 0.4          # ~ height * tan(pitch): why the paper discards tilted frames


def test_camera_model_matches_the_simulated_camera():
    assert np.allclose(GEOMETRY.K, SIM_CAMERA.config.intrinsics())


def test_level_and_world_rotations_are_inverse():
    v = np.array([1.0, 2.0, 0.3])
    assert np.allclose(world_to_level(level_to_world(v, 0.7), 0.7), v)


def test_level_body_rotation_matches_the_full_attitude_without_yaw():
    roll, pitch = 0.2, -0.1
    assert np.allclose(rot_level_body(roll, pitch), rot_world_body(roll, pitch, 0.0))


def test_undistortion_with_calibration():
    cam = CameraModel(K=(300.0, 0, 320, 0, 300.0, 240, 0, 0, 1), dist=(0.0, 0.0, 0.0, 0.0))
    g = Geometry(cam)
    assert np.allclose(g.normalized((320.0, 240.0)), [0, 0, 1])
    assert np.allclose(g.normalized((620.0, 240.0)), [1.0, 0, 1])
    barrel = Geometry(CameraModel(K=cam.K, dist=(-0.2, 0.0, 0.0, 0.0)))
    x = barrel.normalized((470.0, 240.0))[0]         # observed at x_d = 0.5
    assert x * (1 - 0.2 * x**2) == pytest.approx(0.5, abs=1e-4)  # x_d = x (1 + k1 r^2): barrel pulled it inward
    assert x > 0.5


def test_expected_area_of_a_level_deck():
    f = GEOMETRY.K[0, 0]
    assert GEOMETRY.expected_area_px(4.0, 1.0) == pytest.approx((f / 4.0) ** 2)


def test_bad_camera_model_names_the_field():
    with pytest.raises(ValueError, match="K must have 9"):
        CameraModel(K=(1.0, 2.0))
