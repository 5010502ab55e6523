"""Autopilot profiles (companion/core/autopilot_profile.py), pure, and the supervisor flying PX4's rules."""
from __future__ import annotations

import struct

import pytest
from pymavlink import mavutil

from companion.config import load_config
from companion.core.autopilot_profile import (ARDUCOPTER_MODES, ARDUPILOT, PX4, PX4_MODES, profile_for,
                                              px4_custom_mode)
from companion.core.mission import (LANDED_IN_AIR, LANDED_ON_GROUND, ControlConfig, Mission, MissionConfig,
                                    MissionInputs, Signal, State)
from companion.core.pipeline import Telemetry
from companion.core.requests import Arm, Disarm, SetMode
from companion.core.supervisor import Health, OperatorCommand, StepInputs, Supervisor
from companion.mavlink.link import decode_param
from companion.service_config import LinkSettings

CONFIG = load_config("sim")
DT = 1.0 / 30.0


# -- modes ---------------------------------------------------------------------------------------------
def test_arducopter_mode_numbers_are_pymavlinks():
    assert ARDUCOPTER_MODES == {name: number for number, name in mavutil.mode_mapping_acm.items()}


def test_px4_custom_mode_is_main_and_sub_mode_as_the_sitl_reported_them():
    assert PX4.custom_mode("AUTO.LOITER") == 0x03040000
    assert PX4.custom_mode("AUTO.TAKEOFF") == 0x02040000
    assert PX4.custom_mode("AUTO.LAND") == 0x06040000
    assert PX4.custom_mode("AUTO.RTL") == 0x05040000
    assert PX4.custom_mode("OFFBOARD") == 0x00060000
    for name in PX4_MODES:
        assert PX4.mode_name(PX4.custom_mode(name)) == name


def test_px4_mode_numbers_agree_with_pymavlinks_px4_map():
    for ours, theirs in (("AUTO.LOITER", "LOITER"), ("AUTO.RTL", "RTL"), ("AUTO.LAND", "LAND"),
                         ("AUTO.TAKEOFF", "TAKEOFF"), ("OFFBOARD", "OFFBOARD"), ("POSCTL", "POSCTL")):
        _, main, sub = mavutil.px4_map[theirs]
        assert PX4.custom_mode(ours) == px4_custom_mode(main, sub)


def test_set_mode_params_are_each_autopilots_do_set_mode():
    assert ARDUPILOT.set_mode_params("GUIDED") == (1.0, 4.0, 0.0)
    assert PX4.set_mode_params("AUTO.LOITER") == (1.0, 4.0, 3.0)     # DO_SET_MODE(1, 4, 3), as on the SITL
    assert PX4.set_mode_params("OFFBOARD") == (1.0, 6.0, 0.0)
    with pytest.raises(ValueError, match="unknown mode 'GUIDED' for PX4"):
        PX4.set_mode_params("GUIDED")


def test_the_profile_comes_from_the_heartbeat_unless_forced():
    assert profile_for(12) is PX4 and profile_for(3) is ARDUPILOT
    assert profile_for(3, "px4") is PX4
    with pytest.raises(ValueError, match="autopilot: 'inav'"):
        profile_for(3, "inav")


# -- PX4's intents -------------------------------------------------------------------------------------
def test_px4_takes_control_only_after_a_second_of_stream_and_never_when_already_offboard():
    assert PX4.take_control("AUTO.LOITER", 0.5) is None
    assert PX4.take_control("AUTO.LOITER", 1.0) == SetMode("OFFBOARD")
    assert PX4.take_control("OFFBOARD", 5.0) is None
    assert ARDUPILOT.take_control("LOITER", 0.0) == SetMode("GUIDED")


def test_px4_takes_off_by_arming_in_offboard_and_never_asks_for_nav_takeoff():
    assert PX4.take_off("AUTO.LOITER", False, LANDED_ON_GROUND, 4.0) is None      # the supervisor claims first
    assert PX4.take_off("OFFBOARD", False, LANDED_ON_GROUND, 4.0) == Arm()
    assert PX4.take_off("OFFBOARD", True, LANDED_ON_GROUND, 4.0) is None           # the climb is a setpoint
    assert PX4.climbs_with_setpoints and not ARDUPILOT.climbs_with_setpoints


def test_px4_holds_in_auto_loiter_or_lands_and_hands_over_to_auto_loiter():
    assert PX4.hold_mode("BRAKE") == PX4.hold_mode("LOITER") == "AUTO.LOITER"
    assert PX4.hold_mode("LAND") == "AUTO.LAND"
    assert PX4.let_go("OFFBOARD", False) == SetMode("AUTO.LOITER") and PX4.let_go("AUTO.LOITER", False) is None
    assert PX4.keep_streaming("OFFBOARD", True) and not PX4.keep_streaming("AUTO.LOITER", True)
    assert not PX4.keep_streaming("OFFBOARD", False)


def test_px4_disarm_waits_past_com_disarm_land_and_ardupilot_does_not():
    assert not PX4.may_disarm(2.5) and PX4.may_disarm(3.0)
    assert ARDUPILOT.may_disarm(0.0)


def test_failsafe_settings_that_end_in_rtl_are_reported():
    assert any("RTL" in p for p in PX4.parameter_problems({"COM_OBL_RC_ACT": 0.0}))      # PX4's default
    assert any("RTL" in p for p in PX4.parameter_problems({"COM_OBL_RC_ACT": 3.0}))
    assert PX4.parameter_problems({"COM_OBL_RC_ACT": 5.0, "COM_OF_LOSS_T": 1.0}) == []
    assert ARDUPILOT.parameter_problems({"COM_OBL_RC_ACT": 3.0}) == []


def test_an_arducopter_climb_rate_scale_other_than_the_attitude_laws_is_reported():
    # GUIDED_NOGPS scales an attitude target's thrust by WPNAV_SPEED_UP and _DN (ArduCopter's 250 and 150 cm/s).
    assert ARDUCOPTER_PARAMS == ARDUPILOT.preflight_params
    assert ARDUPILOT.parameter_problems({"WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0}, ControlConfig()) == []
    (problem,) = ARDUPILOT.parameter_problems({"WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 300.0}, ControlConfig())
    assert problem.startswith("WPNAV_SPEED_DN 300 cm/s") and "control.attitude_speed_down_mps: 3" in problem
    assert ARDUPILOT.parameter_problems({"WPNAV_SPEED_DN": 300.0}) == []          # no control config: nothing to say


ARDUCOPTER_PARAMS = ("WPNAV_SPEED_UP", "WPNAV_SPEED_DN")


def test_integer_parameters_are_bit_packed_on_px4_and_cast_on_ardupilot():
    packed = struct.unpack("<f", struct.pack("<i", 5))[0]
    assert decode_param(packed, mavutil.mavlink.MAV_PARAM_TYPE_INT32, bit_packed=True) == 5.0
    assert decode_param(5.0, mavutil.mavlink.MAV_PARAM_TYPE_INT32, bit_packed=False) == 5.0
    assert decode_param(1.5, mavutil.mavlink.MAV_PARAM_TYPE_REAL32, bit_packed=True) == 1.5


def test_the_connection_default_follows_the_autopilot_setting():
    assert LinkSettings(autopilot="px4").connect == "udpin:0.0.0.0:14540"
    assert LinkSettings().connect == "tcp:127.0.0.1:5760"
    assert LinkSettings(autopilot="px4", connect="tcp:127.0.0.1:5760").connect == "tcp:127.0.0.1:5760"
    with pytest.raises(ValueError, match="autopilot"):
        LinkSettings(autopilot="apm")


# -- the supervisor on PX4 -----------------------------------------------------------------------------
def px4_supervisor() -> Supervisor:
    return Supervisor(CONFIG, CONFIG.service.safety, profile=PX4)


def ground(mode: str = "AUTO.LOITER", armed: bool = False) -> Telemetry:
    return Telemetry(p_local=(0.0, 0.0, -1.1), v_local=(0.0, 0.0, 0.0), range_m=0.0, range_age_s=0.0,
                     alt_above_home_m=0.0, armed=armed, mode=mode, landed_state=LANDED_ON_GROUND)


def air(mode: str = "OFFBOARD", height_m: float = 4.0) -> Telemetry:
    return Telemetry(p_local=(0.0, 0.0, -height_m), v_local=(0.0, 0.0, 0.0), range_m=height_m, range_age_s=0.0,
                     alt_above_home_m=height_m, armed=True, mode=mode, landed_state=LANDED_IN_AIR)


def inputs(t: float, telemetry: Telemetry, *signals: Signal) -> StepInputs:
    return StepInputs(t, telemetry, Health(), None, tuple(OperatorCommand(s) for s in signals))


def test_a_px4_takeoff_streams_a_stop_for_a_second_before_asking_for_offboard():
    s = px4_supervisor()
    s.start(0.0, ground())
    d = s.step(inputs(0.0, ground(), Signal.TAKEOFF))
    assert d.state == State.TAKING_OFF and d.setpoint == (0.0, 0.0, 0.0, 0.0) and not d.requests
    asked = []
    for k in range(1, 70):
        d = s.step(inputs(k * DT, ground()))
        assert d.setpoint == (0.0, 0.0, 0.0, 0.0) and not d.in_control
        asked += [k * DT for r in d.requests if r == SetMode("OFFBOARD")]
    # Asked once the stream has run 1 s, and again a retry later: the heartbeat still says AUTO.LOITER
    # (PX4 acks OFFBOARD without switching), so control is not assumed.
    assert asked[0] == pytest.approx(1.0, abs=DT) and len(asked) == 2


def test_in_offboard_a_px4_takeoff_arms_then_climbs_on_setpoints():
    s = px4_supervisor()
    s.start(0.0, ground())
    s.step(inputs(0.0, ground(), Signal.TAKEOFF))
    d = s.step(inputs(DT, ground("OFFBOARD")))
    assert d.in_control and Arm() in d.requests and d.setpoint[2] == 0.0
    d = s.step(inputs(2 * DT, ground("OFFBOARD", armed=True)))
    assert d.setpoint[2] == -CONFIG.control.climb_mps


def test_stopping_in_offboard_hands_over_to_auto_loiter_and_streams_until_the_heartbeat_shows_it():
    s = px4_supervisor()
    s.start(0.0, air())
    d = s.stop(DT, air(), "signal SIGTERM")
    assert d.requests == (SetMode("AUTO.LOITER"),)
    d = s.step(inputs(2 * DT, air()))
    assert d.setpoint == (0.0, 0.0, 0.0, 0.0) and not d.in_control         # no lapse: PX4 would RTL
    d = s.step(inputs(3 * DT, air("AUTO.LOITER")))
    assert d.setpoint is None


def test_after_a_px4_touchdown_the_stream_goes_on_and_the_companion_leaves_the_disarm_to_px4():
    s = px4_supervisor()
    s.start(0.0, ground())
    s.pipeline.mission.state = State.LANDED
    for k in range(int(2.5 / DT)):
        d = s.step(inputs(k * DT, ground("OFFBOARD", armed=True)))
        assert d.setpoint is not None and Disarm() not in d.requests
    d = s.step(inputs(1.0 + 0.5, ground("OFFBOARD", armed=False)))
    assert d.setpoint is None and d.requests == (SetMode("AUTO.LOITER"),)     # disarmed: handed over


def test_a_takeoff_waits_for_px4s_own_disarm_after_a_landing():
    s = px4_supervisor()
    s.start(0.0, ground())
    d = s.step(inputs(0.0, ground("OFFBOARD", armed=True), Signal.TAKEOFF))
    assert "waiting for the autopilot to disarm" in d.acks[0].reason and d.state == State.LANDED


def test_on_a_deck_faster_than_px4s_land_detector_allows_the_touchdown_is_the_contact():
    def contact(v_deck: float) -> State:
        m = Mission(MissionConfig(), ControlConfig(), State.LANDING, PX4)
        state = None
        for k in range(30):
            out = m.step(MissionInputs(
                t=k * DT, signals=frozenset(), seen=False, measured_error_m=None, height_m=0.0, range_m=0.0,
                range_min_m=0.0, alt_above_home_m=0.0, armed=True, mode="OFFBOARD", landed_state=LANDED_IN_AIR,
                v_uav_world=(v_deck, 0.0), v_platform_world=(v_deck, 0.0), vz_uav_mps=0.0))
            state = out.state
        return state

    assert contact(1.0) == State.LANDING            # waits for PX4's ON_GROUND
    assert contact(2.0) == State.LANDED             # PX4 would never say it: the contact is the touchdown
