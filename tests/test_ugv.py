import math

import numpy as np
import pytest

from sitl_mock.sim.ugv import Ugv, UgvConfig


def drive(config: UgvConfig, seconds: float, dt: float = 0.05, seed: int = 0) -> tuple[Ugv, np.ndarray]:
    ugv = Ugv(config, np.random.default_rng(seed))
    path = []
    t = 0.0
    for _ in range(int(seconds / dt)):
        ugv.step(t, dt)
        t += dt
        path.append((ugv.state.north, ugv.state.east))
    return ugv, np.array(path)


def fit_circle_radius(points: np.ndarray) -> float:
    # Algebraic least-squares circle fit: x^2 + y^2 + D x + E y + F = 0.
    x, y = points[:, 0], points[:, 1]
    A = np.column_stack([x, y, np.ones_like(x)])
    D, E, F = np.linalg.lstsq(A, -(x**2 + y**2), rcond=None)[0]
    return math.sqrt(D**2 / 4 + E**2 / 4 - F)


def test_circle_radius_is_v_over_w_times_slip():
    cfg = UgvConfig(trajectory="circular", v_mps=0.5, w_radps=0.05, slip_factor=1.2, drift_std_mps=0.0)
    _, path = drive(cfg, seconds=2 * math.pi / 0.05 * 1.2)
    r = fit_circle_radius(path[200:])        # after the speed ramp
    assert r == pytest.approx(12.0, rel=0.02)


def test_circle_without_slip_is_v_over_w():
    cfg = UgvConfig(trajectory="circular", v_mps=0.7, w_radps=0.07, slip_factor=1.0, drift_std_mps=0.0)
    _, path = drive(cfg, seconds=100)
    assert fit_circle_radius(path[200:]) == pytest.approx(10.0, rel=0.02)


def test_drift_moves_successive_circles():
    cfg = UgvConfig(trajectory="circular", drift_std_mps=0.05, drift_tau_s=30.0)
    ugv_a, path_a = drive(cfg, seconds=300, seed=1)
    cfg0 = UgvConfig(trajectory="circular", drift_std_mps=0.0)
    _, path_b = drive(cfg0, seconds=300, seed=1)
    assert np.max(np.linalg.norm(path_a - path_b, axis=1)) > 0.5


def test_linear_goes_straight_at_speed():
    ugv, path = drive(UgvConfig(trajectory="linear", v_mps=0.5, drift_std_mps=0.0), seconds=20)
    assert ugv.state.v_mps == pytest.approx(0.5)
    assert path[-1, 0] == pytest.approx(0.5 * 20 - 0.25, abs=0.05)  # the 1 s ramp at 0.5 m/s^2 loses 0.25 m
    assert abs(path[-1, 1]) < 1e-9


def test_back_and_forth_returns_near_start():
    cfg = UgvConfig(trajectory="back_and_forth", v_mps=0.5, back_and_forth_m=5.0, drift_std_mps=0.0)
    _, path = drive(cfg, seconds=20.5)
    assert path[:, 0].max() > 4.0
    assert abs(path[-1, 0]) < 1.0


def test_square_turns_by_quarter_turns():
    cfg = UgvConfig(trajectory="square", v_mps=1.0, w_radps=0.5, square_side_m=5.0, slip_factor=1.0,
                    drift_std_mps=0.0, accel_max_mps2=100.0, yaw_accel_max_radps2=100.0)
    ugv, _ = drive(cfg, seconds=5.0 + math.pi / 2 / 0.5 + 0.01, dt=0.001)
    assert ugv.state.yaw == pytest.approx(math.pi / 2, abs=0.02)


def test_random_is_deterministic_under_seed_and_varies_between_seeds():
    cfg = UgvConfig(trajectory="random", v_mps=0.7, w_radps=0.1)
    _, a = drive(cfg, seconds=60, seed=3)
    _, b = drive(cfg, seconds=60, seed=3)
    _, c = drive(cfg, seconds=60, seed=4)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_unknown_trajectory_is_refused_with_its_name():
    with pytest.raises(ValueError, match="zigzag"):
        UgvConfig(trajectory="zigzag")
