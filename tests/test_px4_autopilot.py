"""PX4's rules, as the model reproduces them: each test is one thing a real PX4 SITL (1.17 dev, SIH) did
(../shared/PX4_SITL.md)."""
import math

import pytest

from sitl_mock.sim.autopilot import Arm, Disarm, Frame, Land, LandedState, MavResult, PositionTarget, SetMode, Takeoff
from sitl_mock.sim.px4_autopilot import Px4Autopilot, Px4Mode, px4_custom_mode
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.world import World, WorldConfig

DT = 1 / 120
VEL_ONLY = 0b0000_1101_1100_0111


def make(trajectory: str = "stationary", **ugv) -> Px4Autopilot:
    return Px4Autopilot(World(WorldConfig(ugv=UgvConfig(trajectory=trajectory, **ugv))))


def vel(n: float = 0.0, e: float = 0.0, d: float = 0.0) -> PositionTarget:
    return PositionTarget(Frame.LOCAL_NED, VEL_ONLY, velocity=(n, e, d))


def run(ap: Px4Autopilot, seconds: float, setpoint: PositionTarget | None = None, rate_hz: float = 20.0) -> None:
    every = max(1, int(round(1 / (rate_hz * DT))))
    for i in range(int(round(seconds / DT))):
        if setpoint is not None and i % every == 0:
            ap.set_position_target(setpoint)
        ap.step(DT)


def height(ap: Px4Autopilot) -> float:
    return ap.relative_alt_m()


def offboard_airborne(ap: Px4Autopilot, alt: float = 4.0) -> Px4Autopilot:
    """Ready, a stream, OFFBOARD, armed, climbed on an upward setpoint to about alt."""
    run(ap, 4.0)
    run(ap, 1.0, vel())
    assert ap.command(SetMode(Px4Mode.OFFBOARD)) == MavResult.ACCEPTED
    assert ap.command(Arm()) == MavResult.ACCEPTED
    run(ap, alt / 1.0, vel(d=-1.0))
    run(ap, 1.0, vel())
    return ap


def test_custom_mode_is_main_and_sub_mode_as_px4_reports_them():
    assert int(Px4Mode.AUTO_LOITER) == 0x03040000 == px4_custom_mode(4, 3)
    assert int(Px4Mode.AUTO_TAKEOFF) == 0x02040000
    assert int(Px4Mode.AUTO_LAND) == 0x06040000
    assert int(Px4Mode.AUTO_RTL) == 0x05040000
    assert int(Px4Mode.OFFBOARD) == 0x00060000


def test_boots_in_auto_loiter_disarmed_and_on_the_ground():
    ap = make()
    assert ap.mode == Px4Mode.AUTO_LOITER and not ap.armed and ap.landed_state == LandedState.ON_GROUND


def test_arming_is_temporarily_rejected_for_the_first_seconds_then_accepted_in_auto_loiter():
    ap = make()
    run(ap, 2.0)
    assert ap.command(Arm()) == MavResult.TEMPORARILY_REJECTED and not ap.armed
    run(ap, 2.5)
    assert ap.command(Arm()) == MavResult.ACCEPTED and ap.armed


def test_armed_and_idle_on_the_ground_it_disarms_after_ten_seconds():
    ap = make()
    run(ap, 4.1)
    ap.command(Arm())
    run(ap, 9.5)
    assert ap.armed
    run(ap, 1.0)
    assert not ap.armed


def test_nav_takeoff_climbs_in_auto_takeoff_then_loiters_at_the_altitude():
    ap = make()
    run(ap, 4.1)
    ap.command(Arm())
    assert ap.command(Takeoff(math.nan)) == MavResult.ACCEPTED     # NaN: MIS_TAKEOFF_ALT, 2.5 m
    assert ap.mode == Px4Mode.AUTO_TAKEOFF and ap.landed_state == LandedState.TAKEOFF
    run(ap, 3.0)
    assert ap.mode == Px4Mode.AUTO_TAKEOFF and height(ap) > 0.3
    run(ap, 4.0)                                                    # the SITL: 2.5 m after 6.1 s
    assert ap.mode == Px4Mode.AUTO_LOITER and ap.landed_state == LandedState.IN_AIR
    assert height(ap) == pytest.approx(2.5, abs=0.15)


def test_offboard_without_a_stream_is_acked_but_the_mode_stays():
    ap = make()
    run(ap, 4.0)
    assert ap.command(SetMode(Px4Mode.OFFBOARD)) == MavResult.ACCEPTED
    assert ap.mode == Px4Mode.AUTO_LOITER


def test_offboard_with_a_stream_on_the_ground_then_arming_and_an_upward_setpoint_takes_off():
    ap = make()
    run(ap, 4.1)
    run(ap, 0.5, vel())
    assert ap.command(SetMode(Px4Mode.OFFBOARD)) == MavResult.ACCEPTED and ap.mode == Px4Mode.OFFBOARD
    assert ap.command(Arm()) == MavResult.ACCEPTED
    run(ap, 2.0, vel(d=-1.0))
    assert ap.landed_state == LandedState.IN_AIR and height(ap) > 1.0


def test_setpoints_stopping_in_offboard_end_in_auto_rtl_after_2_05_s():
    ap = offboard_airborne(make())
    run(ap, 2.0)
    assert ap.mode == Px4Mode.OFFBOARD
    run(ap, 0.1)
    assert ap.mode == Px4Mode.AUTO_RTL and ap.in_failsafe
    run(ap, 10.0)
    assert height(ap) > 10.0                                        # climbing to RTL_RETURN_ALT, 30 m


def test_hold_is_auto_loiter_at_once():
    ap = offboard_airborne(make())
    assert ap.command(SetMode(Px4Mode.AUTO_LOITER)) == MavResult.ACCEPTED and ap.mode == Px4Mode.AUTO_LOITER
    h = height(ap)
    run(ap, 5.0)
    assert height(ap) == pytest.approx(h, abs=0.2) and ap.armed


def test_a_velocity_descent_in_offboard_lands_with_no_landing_state_and_disarms_two_seconds_later():
    ap = offboard_airborne(make(), alt=2.0)
    states = set()
    for _ in range(int(8.0 / DT)):
        ap.set_position_target(vel(d=0.7))
        ap.step(DT)
        states.add(ap.landed_state)
        if ap.landed_state == LandedState.ON_GROUND:
            break
    assert ap.landed_state == LandedState.ON_GROUND and LandedState.LANDING not in states
    run(ap, 1.5, vel(d=0.7))
    assert ap.armed
    run(ap, 1.0, vel(d=0.7))
    assert not ap.armed and ap.mode == Px4Mode.OFFBOARD            # it stays in OFFBOARD


def test_the_land_detector_needs_the_horizontal_speed_under_lndmc_xy_vel_max():
    for speed, landed in ((1.0, True), (2.0, False)):
        ap = make("linear", v_mps=speed)
        run(ap, 4.1)
        run(ap, 1.0, vel(n=speed))
        ap.command(SetMode(Px4Mode.OFFBOARD))
        ap.command(Arm())
        run(ap, 1.0, vel(n=speed, d=-0.5))
        run(ap, 6.0, vel(n=speed, d=0.5))
        assert ap.world.contact == "deck" and ap.armed
        assert (ap.landed_state == LandedState.ON_GROUND) == landed


def test_nav_land_reports_landing_then_disarms_and_returns_to_auto_loiter():
    ap = offboard_airborne(make(), alt=2.0)
    assert ap.command(Land()) == MavResult.ACCEPTED and ap.mode == Px4Mode.AUTO_LAND
    run(ap, 0.5)
    assert ap.landed_state == LandedState.LANDING
    run(ap, 12.0)
    assert not ap.armed and ap.mode == Px4Mode.AUTO_LOITER


def test_disarm_in_the_air_is_denied_and_a_disarmed_vehicle_accepts_it():
    ap = offboard_airborne(make())
    assert ap.command(Disarm()) == MavResult.DENIED and ap.armed
    assert make().command(Disarm()) == MavResult.ACCEPTED


def test_the_px4_personality_follows_velocity_steps_as_the_recorded_px4_sih_did():
    """data/px4_offboard_velocity_response.csv replayed: the fitted response (`velocity_response --fit-px4`:
    RMS 0.154 m/s) against ArduCopter's old lag (tau 0.35 s, reaching the setpoint)."""
    from pathlib import Path

    from sitl_mock.lab.velocity_response import RECORDINGS, read, rms_error
    from sitl_mock.sim.vehicle import FirstOrderConfig

    rows = read(Path(__file__).resolve().parents[1] / "data" / RECORDINGS["px4"])
    fitted = rms_error("px4", rows)
    assert fitted < 0.2
    assert fitted < 0.8 * rms_error("px4", rows, FirstOrderConfig(tau_s=0.35, gain=1.0))
