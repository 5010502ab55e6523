"""ArduCopter's rules, as the model reproduces them (driven directly, no sockets)."""
import math

import numpy as np
import pytest

from sitl_mock.sim.autopilot import (
    Arm, AttitudeTarget, Autopilot, AutopilotConfig, Disarm, Frame, Land, LandedState, MavResult, Mode,
    PositionTarget, SetMode, Takeoff,
)
from sitl_mock.sim.faults import EkfFaults, Faults
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.world import WindConfig, World, WorldConfig

DT = 1 / 120
VEL_ONLY = 0b0000_1101_1100_0111        # ignore position, acceleration, yaw, yaw rate
VEL_YAW_RATE = 0b0000_0101_1100_0111    # velocity + yaw rate


def make(trajectory: str = "stationary", **ugv) -> Autopilot:
    return Autopilot(World(WorldConfig(ugv=UgvConfig(trajectory=trajectory, **ugv))))


def run(ap: Autopilot, seconds: float, setpoint: PositionTarget | None = None, rate_hz: float = 10.0) -> None:
    every = max(1, int(round(1 / (rate_hz * DT))))
    for i in range(int(round(seconds / DT))):
        if setpoint is not None and i % every == 0:
            ap.set_position_target(setpoint)
        ap.step(DT)


def airborne(ap: Autopilot, alt: float = 4.0) -> Autopilot:
    assert ap.command(SetMode(Mode.GUIDED)) == MavResult.ACCEPTED
    assert ap.command(Arm()) == MavResult.ACCEPTED
    assert ap.command(Takeoff(alt)) == MavResult.ACCEPTED
    run(ap, alt / 1.0 + 3.0)
    return ap


def vel(n: float, e: float = 0.0, d: float = 0.0, frame: Frame = Frame.LOCAL_NED) -> PositionTarget:
    return PositionTarget(frame, VEL_ONLY, velocity=(n, e, d))


def test_takeoff_climbs_to_altitude_above_home_as_the_real_sitl_did():
    # The real SITL's NAV_TAKEOFF to 4 m (ship at 4 m/s): 0.53 m up 2.31 s after the command, 2.49 m after 3.66 s.
    ap = make()
    ap.command(SetMode(Mode.GUIDED)); ap.command(Arm()); ap.command(Takeoff(4.0))
    run(ap, 2.31)
    assert ap.landed_state == LandedState.TAKEOFF
    assert -ap.world.truth.p_world[2] - 0.5 == pytest.approx(0.53, abs=0.1)
    run(ap, 3.66 - 2.31)
    assert -ap.world.truth.p_world[2] - 0.5 == pytest.approx(2.49, abs=0.15)
    run(ap, 5.0)
    assert ap.landed_state == LandedState.IN_AIR
    assert -ap.world.truth.p_world[2] == pytest.approx(4.5, abs=0.15)   # 4 m above home on the 0.5 m deck


def test_a_takeoff_on_the_deck_is_on_ground_until_lift_off_and_a_repeated_command_does_not_restart_it():
    ap = make()
    ap.command(SetMode(Mode.GUIDED)); ap.command(Arm()); ap.command(Takeoff(4.0))
    run(ap, 1.0)
    assert ap.landed_state == LandedState.ON_GROUND           # GCS_MAVLINK_Copter::landed_state: land_complete
    assert ap.command(Takeoff(4.0)) == MavResult.ACCEPTED     # the companion's retry while spooling up
    run(ap, 0.8)
    assert ap.landed_state == LandedState.TAKEOFF and ap.world.contact is None    # lifted off at 1.6 s all the same


def test_takeoff_from_a_moving_deck_stops_from_the_decks_velocity_instead_of_flying_back():
    """takeoff.cpp: on the deck the NE controller is relaxed (its targets follow the deck), then
    input_vel_accel_NE(0, 0) shapes the velocity the vehicle lifted off with down to zero: it stops ahead of the
    lift-off point, it does not return to where NAV_TAKEOFF came. The real SITL (ship at 4 m/s) stopped 1.2-2.3 m
    past the lift-off, at the lean angle's acceleration."""
    v = 4.0
    ap = make("linear", v_mps=v, drift_std_mps=0.0)
    run(ap, 12.0)                                         # the UGV up to speed, carrying the UAV
    assert ap.command(SetMode(Mode.GUIDED)) == MavResult.ACCEPTED
    assert ap.command(Arm()) == MavResult.ACCEPTED
    assert ap.command(Takeoff(4.0)) == MavResult.ACCEPTED
    lift_n, norths = None, []
    for _ in range(int(round(8.0 / DT))):
        ap.step(DT)
        if lift_n is None and ap.world.contact is None:
            lift_n = ap.world.truth.p_world[0]
            assert ap.world.truth.v_world[0] == pytest.approx(v, abs=0.1)
        if lift_n is not None:
            norths.append(ap.world.truth.p_world[0])
    assert min(norths) >= lift_n - 0.01                   # never back towards the takeoff command's position
    stop = norths[-1] - lift_n
    assert 1.2 <= stop <= 2.3
    assert abs(ap.world.truth.v_world[0]) < 0.1 and ap.landed_state == LandedState.IN_AIR
    assert ap.world.deck_pose().north - norths[-1] > 20.0   # the deck drove on


@pytest.mark.parametrize("mode", [Mode.STABILIZE, Mode.LOITER])
def test_takeoff_fails_outside_guided(mode):
    ap = make()
    ap.command(SetMode(mode)); ap.command(Arm())
    assert ap.command(Takeoff(4.0)) == MavResult.FAILED


def test_takeoff_fails_disarmed_and_in_flight():
    ap = make()
    ap.command(SetMode(Mode.GUIDED))
    assert ap.command(Takeoff(4.0)) == MavResult.FAILED
    airborne(ap)
    assert ap.command(Takeoff(6.0)) == MavResult.FAILED


def test_velocity_moves_the_vehicle_at_the_commanded_speed():
    ap = airborne(make())
    x0 = ap.world.truth.p_world[0]
    run(ap, 10.0, vel(0.5))
    assert ap.world.truth.p_world[0] - x0 == pytest.approx(5.0, abs=0.35)


def test_body_frame_velocity_is_rotated_by_yaw_only():
    ap = airborne(make())
    yaw_only = 0b0000_1001_1111_1111                  # ignore position, velocity, acceleration, yaw rate
    run(ap, 4.0, PositionTarget(Frame.LOCAL_NED, yaw_only, yaw=math.pi / 2))
    assert ap.world.truth.yaw == pytest.approx(math.pi / 2, abs=0.05)
    p0 = ap.world.truth.p_world.copy()
    run(ap, 5.0, vel(1.0, frame=Frame.BODY_NED))       # forward = east now
    d = ap.world.truth.p_world - p0
    assert d[1] > 3.5 and abs(d[0]) < 0.5


def test_velocity_during_takeoff_climb_takes_over_at_once():
    ap = make()
    ap.command(SetMode(Mode.GUIDED)); ap.command(Arm()); ap.command(Takeoff(10.0))
    run(ap, 2.5)
    run(ap, 2.0, vel(0.5, 0.0, 0.0))
    assert ap.landed_state == LandedState.IN_AIR
    assert ap.world.truth.v_world[0] == pytest.approx(0.5, abs=0.1)
    assert abs(ap.world.truth.v_world[2]) < 0.1          # the climb stopped too


def test_upward_velocity_does_not_lift_a_landed_vehicle():
    ap = make()
    ap.command(SetMode(Mode.GUIDED)); ap.command(Arm())
    run(ap, 3.0, vel(0.0, 0.0, -1.0))
    assert ap.world.contact == "deck"
    assert ap.landed_state == LandedState.ON_GROUND


def test_setpoint_timeout_stops_the_vehicle():
    ap = airborne(make())
    run(ap, 3.0, vel(1.0))
    ap.set_position_target(vel(1.0))
    run(ap, 2.5)
    assert ap.world.truth.v_world[0] > 0.9              # within GUID_TIMEOUT it keeps going
    run(ap, 2.5)
    assert abs(ap.world.truth.v_world[0]) < 0.05         # then it stops


def test_setpoints_are_ignored_outside_guided():
    ap = airborne(make())
    ap.command(SetMode(Mode.LOITER))
    p0 = ap.world.truth.p_world.copy()
    run(ap, 5.0, vel(1.0))
    assert np.linalg.norm(ap.world.truth.p_world - p0) < 0.2
    assert ap.ignored_setpoints > 0


def test_guided_velocity_descent_touches_down_armed_then_disarm_is_accepted():
    ap = airborne(make())
    assert ap.command(Disarm()) == MavResult.FAILED       # flying
    run(ap, 4.0 / 0.5 + ap.config.land_detect_s + 0.5, vel(0.0, 0.0, 0.5))   # 4 m down, then the land detector
    assert ap.landed_state == LandedState.ON_GROUND
    assert ap.armed
    assert ap.command(Disarm()) == MavResult.ACCEPTED
    assert not ap.armed


def test_landed_in_guided_auto_disarms_after_the_delay():
    ap = make()
    ap.command(SetMode(Mode.GUIDED)); ap.command(Arm())
    run(ap, 9.0)
    assert ap.armed
    run(ap, 1.5)
    assert not ap.armed


def test_land_mode_comes_down_and_disarms():
    ap = airborne(make())
    assert ap.command(Land()) == MavResult.ACCEPTED
    assert ap.mode == Mode.LAND
    run(ap, 3.0)
    assert ap.landed_state == LandedState.LANDING
    run(ap, 10.0)
    assert ap.landed_state == LandedState.ON_GROUND and not ap.armed


def test_rtl_goes_home_where_it_armed_not_where_the_deck_is():
    ap = make("linear", v_mps=0.5, drift_std_mps=0.0)
    airborne(ap)
    run(ap, 20.0, vel(0.5))
    assert ap.command(SetMode(Mode.RTL)) == MavResult.ACCEPTED
    run(ap, 80.0)
    p = ap.world.truth.p_world
    assert not ap.armed
    assert math.hypot(p[0], p[1]) < 1.0                  # home
    assert ap.world.deck_pose().north > 40.0             # the deck is long gone
    assert ap.world.touchdowns[-1].surface == "ground"


def test_arming_refused_in_modes_that_do_not_allow_it():
    ap = make()
    ap.command(SetMode(Mode.LAND))
    assert ap.command(Arm()) == MavResult.FAILED
    assert ap.command(Arm(force=True)) == MavResult.ACCEPTED


def test_unknown_mode_fails():
    ap = make()
    assert ap.command(SetMode(99)) == MavResult.FAILED
    assert ap.mode == Mode.STABILIZE


def test_forced_disarm_in_flight_drops_the_vehicle():
    ap = airborne(make())
    assert ap.command(Disarm(force=True)) == MavResult.ACCEPTED
    run(ap, 2.0)
    assert ap.world.touchdowns[-1].crashed


def test_unsupported_frame_stops_the_vehicle():
    ap = airborne(make())
    run(ap, 3.0, vel(1.0))
    run(ap, 3.0, PositionTarget(frame=3, type_mask=VEL_ONLY, velocity=(1.0, 0, 0)))  # GLOBAL_RELATIVE_ALT
    assert abs(ap.world.truth.v_world[0]) < 0.1


def test_velocity_with_yaw_rate_turns():
    ap = airborne(make())
    y0 = ap.world.truth.yaw
    run(ap, 2.0, PositionTarget(Frame.BODY_NED, VEL_YAW_RATE, velocity=(0, 0, 0), yaw_rate=0.5))
    assert ap.world.truth.yaw - y0 == pytest.approx(1.0, abs=0.15)


def test_position_target_in_local_offset_frame():
    ap = airborne(make())
    p0 = ap.p_est()
    run(ap, 0.1)
    ap.set_position_target(PositionTarget(Frame.LOCAL_OFFSET_NED, 0b0000_1101_1111_1000, position=(3.0, -2.0, 0.0)))
    run(ap, 10.0)
    d = ap.world.truth.p_world - ap.world.sensors.ekf_origin_world - p0
    assert d[0] == pytest.approx(3.0, abs=0.3) and d[1] == pytest.approx(-2.0, abs=0.3)


def with_faults(faults, trajectory: str = "stationary") -> Autopilot:
    return Autopilot(World(WorldConfig(ugv=UgvConfig(trajectory=trajectory)), faults))


def test_a_short_ekf_upset_does_not_trigger_the_failsafe():
    ap = airborne(with_faults(Faults(ekf=EkfFaults(unhealthy=(8.0, 0.6)))))
    run(ap, 3.0, vel(0.0))
    assert ap.mode == Mode.GUIDED and not ap.failsafes and not ap.ekf_failsafe


def test_ekf_failsafe_lands_after_one_second_pauses_four_then_descends_without_position():
    ap = airborne(with_faults(Faults(ekf=EkfFaults(unhealthy=(8.0, 5.0)))))
    t_bad = 8.0
    while ap.t < t_bad + 0.9:
        ap.set_position_target(vel(0.0))
        ap.step(DT)
    assert ap.mode == Mode.GUIDED                       # 10 checks at 10 Hz: not yet
    run(ap, 0.3, vel(0.0))
    assert ap.mode == Mode.LAND and ap.ekf_failsafe
    assert ap.failsafes == [(pytest.approx(t_bad + 1.0, abs=0.12), "EKF failsafe: LAND")]
    z0 = ap.world.truth.p_world[2]
    run(ap, 3.0, vel(1.0))                              # setpoints count for nothing in LAND
    assert abs(ap.world.truth.p_world[2] - z0) < 0.1    # the 4 s pause
    run(ap, 3.0)
    assert ap.world.truth.p_world[2] - z0 > 0.5         # then down
    run(ap, 15.0)
    assert not ap.armed and ap.mode == Mode.LAND        # landed and disarmed; the mode stays


def test_a_gps_loss_dead_reckons_then_the_ekf_failsafe_lands_with_the_variances_still_low():
    # ArduCopter's SITL, GUIDED hover, SIM_GPS1_ENABLE 0: the variances stayed at 0.00-0.04, and the failsafe's
    # LAND came 8.2 s after the GPS went (config/ardupilot/README.md). The mock: 7.2 s of dead reckoning, 1 s of
    # checks.
    ap = airborne(with_faults(Faults(ekf=EkfFaults(gps_losses=(8.0, 30.0)))))
    while ap.t < 8.0 + 7.2 + 0.9:
        ap.set_position_target(vel(0.0))
        ap.step(DT)
        assert ap.world.sensors.ekf.variance < ap.config.fs_ekf_thresh
    assert ap.mode == Mode.GUIDED and not ap.failsafes
    assert not ap.world.sensors.ekf.position_ok
    run(ap, 0.3, vel(0.0))
    assert ap.mode == Mode.LAND
    assert ap.failsafes == [(pytest.approx(8.0 + 8.2, abs=0.12), "EKF failsafe: LAND")]


def test_a_gps_loss_shorter_than_the_dead_reckoning_leaves_guided_alone():
    # The real SITL, 4 s without GPS: GUIDED throughout, the local position back within 0.2 m of where it was.
    ap = airborne(with_faults(Faults(ekf=EkfFaults(gps_losses=(8.0, 5.0), drift_mps=0.2))))

    def ekf_error_m() -> float:
        w = ap.world
        return float(np.linalg.norm((np.array(w.sensors.ekf.p_local) - (w.truth.p_world - w.sensors.ekf_origin_world))[:2]))

    run(ap, 12.9 - ap.t, vel(0.0))
    assert ekf_error_m() > 0.5                           # dead reckoning drifted (0.2 m/s for 4.9 s)
    run(ap, 5.0, vel(0.0))
    assert ap.mode == Mode.GUIDED and not ap.failsafes and ap.world.sensors.ekf.position_ok
    assert ekf_error_m() < 0.2                           # the GPS's return took the drift back


def test_ekf_failsafe_in_land_mode_drifts_with_the_wind():
    wind = WorldConfig(ugv=UgvConfig(trajectory="stationary"), wind=WindConfig(north_mps=2.0))
    ap = airborne(Autopilot(World(wind, Faults(ekf=EkfFaults(unhealthy=(8.0, 30.0), drift_mps=0.0)))))
    ap.command(Land())
    run(ap, 2.5)                                        # the EKF goes bad at 8 s; 1 s later the failsafe
    assert ap.failsafes[-1][1] == "EKF failsafe: LAND without position"
    p0 = ap.world.truth.p_world.copy()
    run(ap, 3.0)
    assert ap.world.truth.p_world[0] - p0[0] > 3.0      # blown north, no position hold against 2 m/s


def test_the_ekf_check_is_off_with_fs_ekf_thresh_zero():
    world = World(WorldConfig(ugv=UgvConfig(trajectory="stationary")), Faults(ekf=EkfFaults(unhealthy=(0.0, 60.0))))
    ap = airborne(Autopilot(world, AutopilotConfig(fs_ekf_thresh=0.0)))
    run(ap, 3.0, vel(0.0))
    assert ap.mode == Mode.GUIDED and not ap.failsafes


def fly_attitude(ap: Autopilot, seconds: float, target: AttitudeTarget | None, rate_hz: float = 10.0) -> None:
    every = max(1, int(round(1 / (rate_hz * DT))))
    for i in range(int(round(seconds / DT))):
        if target is not None and i % every == 0:
            ap.set_attitude_target(target)
        ap.step(DT)


def test_guided_nogps_flies_attitude_targets_with_the_thrust_as_a_climb_rate():
    ap = airborne(make())
    assert ap.command(SetMode(Mode.GUIDED_NOGPS)) == MavResult.ACCEPTED
    yaw = ap.yaw_est()
    v0, z0 = ap.world.truth.v_world.copy(), ap.world.truth.p_world[2]
    # Nose down 5 degrees, thrust 0.3: forward (the yaw's direction) and down at 0.4 x WPNAV_SPEED_DN = 0.6 m/s.
    fly_attitude(ap, 2.0, AttitudeTarget(0.0, math.radians(-5.0), yaw, 0.3))
    s = ap.world.truth
    forward = (s.v_world[0] - v0[0]) * math.cos(yaw) + (s.v_world[1] - v0[1]) * math.sin(yaw)
    assert forward > 1.0                                 # g tan 5 degrees is 0.86 m/s^2, less the drag
    assert s.v_world[2] == pytest.approx(0.6, abs=0.05)
    assert s.pitch == pytest.approx(math.radians(-5.0), abs=math.radians(0.5))
    assert s.p_world[2] > z0 + 0.7
    ap.set_position_target(vel(0.0))                     # GUIDED_NOGPS flies no velocity
    assert ap.ignored_setpoints == 1


def test_guided_nogps_is_not_taken_over_by_the_ekf_failsafe_and_its_targets_time_out_level():
    ap = airborne(with_faults(Faults(ekf=EkfFaults(unhealthy=(8.0, 30.0)))))
    ap.command(SetMode(Mode.GUIDED_NOGPS))
    fly_attitude(ap, 12.0 - ap.t, AttitudeTarget(math.radians(3.0), 0.0, ap.yaw_est(), 0.5))
    assert ap.ekf_failsafe and ap.mode == Mode.GUIDED_NOGPS and not ap.failsafes   # requires_GPS() is false
    assert ap.world.truth.roll == pytest.approx(math.radians(3.0), abs=math.radians(0.3))
    fly_attitude(ap, 3.5, None)                          # no target for GUID_TIMEOUT: levelled
    assert ap.failsafes == [(pytest.approx(12.0 + 3.0, abs=0.1), "GUID_TIMEOUT: levelled")]
    assert abs(ap.world.truth.roll) < math.radians(0.3)


def test_an_attitude_descent_onto_the_deck_lands_and_auto_disarms_in_guided_nogps():
    ap = airborne(make())
    ap.command(SetMode(Mode.GUIDED_NOGPS))
    fly_attitude(ap, 9.0, AttitudeTarget(0.0, 0.0, ap.yaw_est(), 0.2))   # 0.9 m/s down from 4 m
    assert ap.world.contact is not None and ap.land_complete and ap.landed_state == LandedState.ON_GROUND
    fly_attitude(ap, ap.config.disarm_delay_s + 0.5, AttitudeTarget(0.0, 0.0, ap.yaw_est(), 0.2))
    assert not ap.armed


def test_guid_timeout_is_recorded_once_per_lapse():
    ap = airborne(make())
    run(ap, 1.0, vel(0.5))
    run(ap, 4.0)
    run(ap, 1.0, vel(0.5))
    run(ap, 4.0)
    assert [name for _, name in ap.failsafes] == ["GUID_TIMEOUT: stopped"] * 2


def _ride_turning_deck(ride: str, press_mps: float = 0.6) -> tuple[Autopilot, float]:
    """Put the UAV 0.3 m above a deck driving a 12 m circle at 1 m/s and command, at 10 Hz, 0.6 m/s down
    (`press_mps` once on the deck) and horizontally either its own velocity (`own`, which the deck gives it)
    or none (`still`: a world position)."""
    ap = airborne(make("circular", v_mps=1.0, w_radps=0.1, drift_std_mps=0.0), alt=1.0)
    _place_above_deck(ap, behind_m=0.0)

    def send(i: int) -> None:
        if i % 12 == 0:
            v = ap.world.truth.v_world[:2] if ride == "own" else (0.0, 0.0)
            ap.set_position_target(vel(float(v[0]), float(v[1]), press_mps if ap.world.contact else 0.6))
    return ap, _fly_onto_deck(ap, 8.0, send)


def _place_above_deck(ap: Autopilot, behind_m: float) -> np.ndarray:
    """The UAV 0.3 m above the deck, behind_m behind its centre, moving with it; the deck's heading (unit vector)."""
    deck, s = ap.world.deck_pose(), ap.world.vehicle.state
    v_deck = ap.world.ugv.v_world().copy()
    u = v_deck[:2] / np.linalg.norm(v_deck[:2])
    s.p_world = np.array([deck.north - behind_m * u[0], deck.east - behind_m * u[1], -deck.height_m - 0.3])
    s.v_world = v_deck
    ap.world.vehicle.reset()
    return u


def _fly_onto_deck(ap: Autopilot, seconds: float, before_step) -> float:
    """Step `seconds`, calling before_step(i) before each step; the lean target's maximum before ON_GROUND (deg)."""
    max_lean = 0.0
    for i in range(int(round(seconds / DT))):
        before_step(i)
        ap.step(DT)
        if ap.landed_state != LandedState.ON_GROUND:
            max_lean = max(max_lean, ap.world.vehicle.lean_target_rad)
    assert ap.world.contact == "deck"
    return math.degrees(max_lean)


def test_on_a_moving_deck_a_lean_request_above_15_degrees_keeps_the_landing_from_being_detected():
    # The deck carries the UAV away from the position target GUIDED integrates from the commanded velocity;
    # the lean it asks for grows to ANGLE_MAX with the body level, as on the real SITL (ship at 1 m/s: the
    # desired roll grew from 1 to 30 degrees in 4 s after contact, and LDET's count kept being reset).
    ap, lean_deg = _ride_turning_deck("still")
    assert lean_deg > 15.0
    assert ap.landed_state != LandedState.ON_GROUND


def test_on_a_moving_deck_riding_with_its_own_velocity_the_landing_is_detected():
    ap, lean_deg = _ride_turning_deck("own")
    assert lean_deg < 15.0
    assert ap.landed_state == LandedState.ON_GROUND and ap.armed


def test_on_the_deck_without_a_descent_demanded_guided_never_detects_the_landing():
    ap, _ = _ride_turning_deck("own", press_mps=0.0)     # the throttle mix stays high: no land detection
    assert ap.landed_state != LandedState.ON_GROUND


ANCHORED = VEL_ONLY & ~0b111      # position offset used too: BODY_NED 0 is where the vehicle is


def _ride_square_corner(anchored: bool) -> tuple[Autopilot, float]:
    """The UAV 0.3 m above a deck driving a 4 m square at 1.3 m/s, 0.2 m behind its centre, descending at 0.6 m/s
    and catching up at 0.2 m/s over the deck's velocity (what a tracking controller asks for); from 0.15 m above
    the deck on (the mission's ride), at 10 Hz, the velocity the UAV had 0.15 s before (telemetry and link),
    velocity only or `anchored`. Contact comes at the deck's first corner. Returns the lean target's maximum
    before ON_GROUND."""
    ap = airborne(make("square", v_mps=1.3, square_side_m=4.0, drift_std_mps=0.0), alt=1.0)
    u = _place_above_deck(ap, behind_m=0.2)
    lag, history = int(round(0.15 / DT)), []

    def send(i: int) -> None:
        history.append(ap.world.truth.v_world[:2].copy())
        if i % 12 == 0:
            v = history[max(0, len(history) - 1 - lag)]
            above = -ap.world.truth.p_world[2] - ap.world.deck_pose().height_m
            if above > 0.15 and not ap.world.contact:
                ap.set_position_target(vel(float(v[0] + 0.2 * u[0]), float(v[1] + 0.2 * u[1]), 0.6))
            elif anchored:
                y = ap.yaw_est()
                fwd, right = math.cos(y) * v[0] + math.sin(y) * v[1], -math.sin(y) * v[0] + math.cos(y) * v[1]
                ap.set_position_target(PositionTarget(Frame.BODY_NED, ANCHORED, velocity=(fwd, right, 0.6)))
            else:
                ap.set_position_target(vel(float(v[0]), float(v[1]), 0.6))
    return ap, _fly_onto_deck(ap, 12.0, send)


def test_riding_an_accelerating_deck_with_velocity_only_guided_winds_the_lean_up():
    # Velocity only, GUIDED's desired position is the integral of its shaped velocity: on a deck turning a corner
    # under the carried UAV it falls away from the UAV, and the lean target winds up to ANGLE_MAX (the beyond_paper
    # sweep's "aborted after touching the deck", 16 of 1522 attempts, all on squares, shuttles or random paths).
    ap, lean_deg = _ride_square_corner(anchored=False)
    assert lean_deg > 25.0
    assert ap.landed_state != LandedState.ON_GROUND


def test_riding_an_accelerating_deck_anchored_on_the_uav_the_landing_is_detected():
    # Position offset 0 in BODY_NED: each setpoint puts GUIDED's position target where the UAV is
    # (posvelaccel_control_start re-initialises the controller from the present motion, once).
    ap, lean_deg = _ride_square_corner(anchored=True)
    assert lean_deg < 14.0
    assert ap.landed_state == LandedState.ON_GROUND and ap.armed


def test_a_position_and_velocity_target_is_shaped_towards_its_position():
    # ArduCopter's input_pos_vel_accel_NE: the UAV goes to the target position and on with its velocity, instead
    # of flying the velocity from wherever it is.
    ap = airborne(make())
    p0 = ap.world.truth.p_world.copy()
    target = PositionTarget(Frame.LOCAL_NED, VEL_ONLY & ~0b111, position=(float(p0[0]) + 2.0, float(p0[1]), float(p0[2])),
                            velocity=(0.0, 0.0, 0.0))
    run(ap, 8.0, target)
    assert np.linalg.norm(ap.world.truth.p_world[:2] - (p0[:2] + (2.0, 0.0))) < 0.1


def test_a_position_velocity_and_acceleration_target_moves_on_with_its_acceleration():
    # posvelaccel: the target's velocity grows with its acceleration between setpoints (update_pos_vel_accel_xy),
    # and the airframe follows it: 0.5 m/s^2 for 3 s from rest is 1.5 m/s and 2.25 m.
    ap = airborne(make())
    p0 = ap.world.truth.p_world.copy()
    ap.set_position_target(PositionTarget(Frame.LOCAL_NED, VEL_ONLY & ~0b111_000_111,
                                          position=tuple(float(x) for x in ap.p_est()), velocity=(0.0, 0.0, 0.0),
                                          acceleration=(0.5, 0.0, 0.0)))
    run(ap, 3.0)
    assert ap._guided.v_target[0] == pytest.approx(1.5, abs=0.01)
    assert ap.world.truth.v_world[0] == pytest.approx(1.5, abs=0.3)
    assert ap.world.truth.p_world[0] - p0[0] == pytest.approx(2.25, abs=0.5)
