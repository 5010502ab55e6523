import math

import pytest

from companion.core.control import AttitudeLaw, ControlConfig, HeightAdaptivePI, climb_thrust, hold_height_vz, landing_vz

PAPER = ControlConfig()


def test_gains_follow_eq_7():
    kp, ki = HeightAdaptivePI(PAPER).gains(4.0)
    assert kp == pytest.approx(0.7 * math.exp(-0.008))
    assert ki == pytest.approx(0.2 * math.exp(-0.008))


def test_proportional_and_integral_action():
    pi = HeightAdaptivePI(PAPER)
    kp, ki = pi.gains(2.0)
    u1 = pi.step((0.5, -0.2), 2.0, 0.1)
    assert u1[0] == pytest.approx(kp * 0.5 + ki * 0.05)
    assert u1[1] == pytest.approx(kp * -0.2 + ki * -0.02)


def test_integral_removes_the_lag_of_a_moving_target():
    # A target moving at 0.5 m/s, a UAV whose velocity is the command: the
    # error must settle near zero thanks to the integral.
    pi = HeightAdaptivePI(PAPER)
    dt, x_uav = 0.05, 0.0
    for k in range(int(60 / dt)):
        x_target = 0.5 * k * dt
        vx, _ = pi.step((x_target - x_uav, 0.0), 4.0, dt)
        x_uav += vx * dt
    assert abs(x_target - x_uav) < 0.05


def test_anti_windup_bounds_the_integral_and_recovers_fast():
    pi = HeightAdaptivePI(PAPER)
    for _ in range(2000):
        pi.step((5.0, 0.0), 4.0, 0.1)          # saturated for 200 s
    u = pi.step((5.0, 0.0), 4.0, 0.1)
    assert u[0] == pytest.approx(PAPER.v_max_mps)
    steps = 0
    while pi.step((-0.5, 0.0), 4.0, 0.1)[0] > 0:
        steps += 1
        assert steps < 200                     # an unbounded integral would take ~2000 steps
    assert steps < 10                      # conditional integration: nothing to unwind


def test_an_integral_zone_leaves_a_large_unsaturated_error_to_the_proportional_term():
    # Catching up 1 m behind the deck after a takeoff: the paper's PI integrates it, and overshoots later.
    paper, zoned = HeightAdaptivePI(PAPER), HeightAdaptivePI(ControlConfig(integral_zone_m=0.3))
    for _ in range(30):                        # 3 s at 1 m: not saturated (0.7 m/s < 2 m/s)
        paper.step((1.0, 0.0), 4.0, 0.1)
        zoned.step((1.0, 0.0), 4.0, 0.1)
    assert paper.step((0.0, 0.0), 4.0, 0.1)[0] > 0.5     # 0.6 m/s left over with nothing to correct
    assert zoned.step((0.0, 0.0), 4.0, 0.1)[0] == 0.0
    for _ in range(10):                        # a small residual is still integrated away
        zoned.step((0.1, 0.0), 4.0, 0.1)
    assert zoned.step((0.0, 0.0), 4.0, 0.1)[0] > 0.0
    with pytest.raises(ValueError, match="integral_zone_m"):
        ControlConfig(integral_zone_m=0.0)


def test_output_keeps_direction_under_the_limit():
    pi = HeightAdaptivePI(PAPER)
    u = pi.step((10.0, 10.0), 4.0, 0.0)
    assert math.hypot(*u) == pytest.approx(2.0)
    assert u[0] == pytest.approx(u[1])


def test_deadband_ignores_small_errors():
    pi = HeightAdaptivePI(ControlConfig(deadband_m=0.05))
    assert pi.step((0.03, -0.04), 4.0, 0.1) == (0.0, 0.0)


def test_descent_law_switches_at_0_7_m():
    assert landing_vz(PAPER, 2.0) == 0.3
    assert landing_vz(PAPER, 0.5) == 2.0
    assert landing_vz(PAPER, 2.0, error_m=5.0) == 0.3       # the paper descends whatever the error


def test_the_descent_waits_for_the_horizontal_error():
    gated = ControlConfig(descent_full_error_m=0.15, descent_hold_error_m=0.3)
    assert landing_vz(gated, 2.0, error_m=0.1) == 0.3
    assert landing_vz(gated, 2.0, error_m=0.225) == pytest.approx(0.15)   # half way: half the rate
    assert landing_vz(gated, 2.0, error_m=0.3) == 0.0
    assert landing_vz(gated, 0.5, error_m=0.6) == 0.0
    assert landing_vz(gated, 2.0, error_m=None) == 0.3       # no measurement: the law's rate


@pytest.mark.parametrize("full, hold", [(0.0, 0.3), (0.3, 0.15), (-1.0, math.inf)])
def test_a_descent_gate_out_of_order_is_refused(full, hold):
    with pytest.raises(ValueError, match="descent_full_error_m"):
        ControlConfig(descent_full_error_m=full, descent_hold_error_m=hold)


def test_height_hold_is_limited():
    assert hold_height_vz(PAPER, 10.0, 4.0) == PAPER.vz_max_mps      # far too high: descend at the limit
    assert hold_height_vz(PAPER, 3.9, 4.0) == pytest.approx(-0.1)


def test_the_attitude_law_leans_towards_the_deck_and_against_its_rate_within_the_tilt_limit():
    law = AttitudeLaw(ControlConfig())
    roll, pitch = law.step((0.5, 0.0), (0.0, 0.0), 0.0)       # the deck 0.5 m ahead: nose down, no roll
    assert pitch == pytest.approx(-math.atan(1.44 * 0.5 / 9.80665)) and roll == 0.0
    roll, pitch = law.step((0.0, 0.3), (0.0, -0.4), 0.0)      # right of the UAV but closing: the rate wins
    assert roll < 0.0 and pitch == 0.0
    roll, pitch = law.step((30.0, 40.0), (0.0, 0.0), 0.0)     # far off: the lean at its limit, the direction kept
    lean = math.atan(math.hypot(math.tan(roll) / math.cos(pitch), math.tan(pitch)))
    assert lean == pytest.approx(math.radians(12.0), abs=1e-6)
    assert math.tan(roll) / math.cos(pitch) / -math.tan(pitch) == pytest.approx(40.0 / 30.0)


def test_the_attitude_laws_integral_removes_a_steady_offset_and_is_bounded():
    law = AttitudeLaw(ControlConfig())
    first = law.step((0.1, 0.0), (0.0, 0.0), 0.1)[1]
    for _ in range(100):
        later = law.step((0.1, 0.0), (0.0, 0.0), 0.1)[1]
    assert later < first                                      # leaning further forward as the error persists
    for _ in range(10_000):
        law.step((5.0, 0.0), (0.0, 0.0), 0.1)
    law_p = AttitudeLaw(ControlConfig(attitude_ki_per_s3=0.0))
    assert math.tan(-law.step((0.1, 0.0), (0.0, 0.0), 0.0)[1]) * 9.80665 == pytest.approx(
        math.tan(-law_p.step((0.1, 0.0), (0.0, 0.0), 0.0)[1]) * 9.80665 + 1.0)   # the integral at its 1 m/s^2 cap
    law.reset()
    assert law.step((0.1, 0.0), (0.0, 0.0), 0.0) == law_p.step((0.1, 0.0), (0.0, 0.0), 0.0)


def test_climb_thrust_is_arducopters_reading_of_the_thrust_as_a_climb_rate():
    c = ControlConfig()
    assert climb_thrust(c, 0.0) == 0.5
    assert climb_thrust(c, 0.3) == pytest.approx(0.5 - 0.3 / 3.0)     # down: WPNAV_SPEED_DN 1.5 m/s is thrust 0
    assert climb_thrust(c, -1.0) == pytest.approx(0.5 + 1.0 / 5.0)    # up: WPNAV_SPEED_UP 2.5 m/s is thrust 1
    assert climb_thrust(c, 2.0) == 0.0 and climb_thrust(c, -9.0) == 1.0
