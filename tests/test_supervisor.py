"""The supervisor: the service's rules, driven step by step with plain values (no sockets, no clocks)."""
from __future__ import annotations

import math

from companion.config import load_config
from companion.core.mission import LANDED_IN_AIR, LANDED_ON_GROUND, Signal, State
from companion.core.pipeline import Telemetry
from companion.core.requests import SetMode
from companion.core.supervisor import AckResult, Health, OperatorCommand, StepInputs, Supervisor

CONFIG = load_config("sim")
DT = 1.0 / 30.0


def supervisor() -> Supervisor:
    return Supervisor(CONFIG, CONFIG.service.safety)


def air(mode: str = "GUIDED", height_m: float = 4.0) -> Telemetry:
    return Telemetry(p_local=(0.0, 0.0, -height_m), v_local=(0.0, 0.0, 0.0), range_m=height_m, range_age_s=0.0,
                     alt_above_home_m=height_m, armed=True, mode=mode, landed_state=LANDED_IN_AIR)


def ground(mode: str = "STABILIZE", armed: bool = False) -> Telemetry:
    return Telemetry(p_local=(0.0, 0.0, 0.0), v_local=(0.0, 0.0, 0.0), range_m=0.01, range_age_s=0.0,
                     alt_above_home_m=0.0, armed=armed, mode=mode, landed_state=LANDED_ON_GROUND)


def inputs(t: float, telemetry: Telemetry, *signals: Signal, **health) -> StepInputs:
    return StepInputs(t, telemetry, Health(**health), None, tuple(OperatorCommand(s) for s in signals))


def test_a_takeoff_signal_is_accepted_and_the_mission_asks_for_guided_at_once():
    s = supervisor()
    s.start(0.0, ground())
    d = s.step(inputs(0.0, ground(), Signal.TAKEOFF))
    assert [a.result for a in d.acks] == [AckResult.ACCEPTED]
    assert d.state == State.TAKING_OFF and SetMode("GUIDED") in d.requests
    assert not d.in_control and d.setpoint is None          # not ours until the autopilot is in GUIDED


def test_a_takeoff_is_denied_with_every_reason_when_preflight_fails():
    s = supervisor()
    s.start(0.0, ground())
    d = s.step(inputs(0.0, ground(), Signal.TAKEOFF, range_age_s=math.inf, battery_pct=10.0, frame_age_s=2.0))
    (ack,) = d.acks
    assert ack.result == AckResult.DENIED
    assert all(why in ack.reason for why in ("rangefinder silent", "no camera frames", "battery low (10%)"))
    assert d.state == State.LANDED and not d.requests


def test_a_takeoff_is_denied_when_the_ekf_or_gps_reports_stopped_coming_and_accepted_once_fresh():
    s = supervisor()
    s.start(0.0, ground())
    limit = CONFIG.service.safety.max_status_age_s
    d = s.step(inputs(0.0, ground(), Signal.TAKEOFF, ekf_report_age_s=limit + 0.5, gps_report_age_s=limit + 1.0))
    (ack,) = d.acks
    assert ack.result == AckResult.DENIED
    assert "EKF_STATUS_REPORT stale" in ack.reason and "GPS_RAW_INT stale" in ack.reason
    d = s.step(inputs(DT, ground(), Signal.TAKEOFF, ekf_report_age_s=0.5, gps_report_age_s=0.5))
    assert [a.result for a in d.acks] == [AckResult.ACCEPTED]


def test_land_and_abort_out_of_turn_are_rejected_with_the_state():
    s = supervisor()
    s.start(0.0, ground())
    d = s.step(inputs(0.0, ground(), Signal.LAND, Signal.ABORT))
    assert [(a.result, a.reason) for a in d.acks] == [
        (AckResult.TEMPORARILY_REJECTED, "land needs TRACKING, state is LANDED"),
        (AckResult.TEMPORARILY_REJECTED, "abort needs LANDING, state is LANDED")]


def test_a_release_stays_released_until_a_takeoff_signal_even_if_a_stale_guided_heartbeat_follows():
    s = supervisor()
    assert s.start(0.0, air()).in_control                    # restarted in the air, in GUIDED: ours
    assert s.step(inputs(DT, air())).setpoint is not None     # re-localizing: climbing
    d = s.step(inputs(2 * DT, air("LOITER")))                 # the pilot takes over
    assert not d.in_control and d.setpoint is None and s.suspended
    assert any("pilot has control" in x.text for x in d.texts)
    for k in range(3, 10):                                    # GUIDED again, but nobody asked us to fly
        d = s.step(inputs(k * DT, air()))
        assert not d.in_control and d.setpoint is None and not d.requests
    d = s.step(inputs(10 * DT, air("LOITER"), Signal.TAKEOFF))
    assert [(a.result, a.reason) for a in d.acks] == [(AckResult.ACCEPTED, "resuming: re-localizing")]
    assert SetMode("GUIDED") in d.requests
    d = s.step(inputs(11 * DT, air()))
    assert d.in_control and d.state == State.RELOCALIZING and d.setpoint is not None


def test_a_camera_hold_is_not_undone_by_the_guided_heartbeat_that_comes_before_brake():
    s = supervisor()
    s.start(0.0, air())
    d = s.step(inputs(DT, air(), frame_age_s=CONFIG.service.safety.camera_hold_after_s + 0.1))
    assert SetMode("BRAKE") in d.requests and not d.in_control
    d = s.step(inputs(2 * DT, air(), frame_age_s=0.0))        # frames back, heartbeat still says GUIDED
    assert not d.in_control and d.setpoint is None and not d.requests


def test_the_battery_rule_acts_when_control_is_taken_with_the_battery_already_low():
    s = supervisor()
    s.start(0.0, ground())
    assert s.step(inputs(0.0, ground(), Signal.TAKEOFF, battery_pct=100.0)).acks[0].result == AckResult.ACCEPTED
    low = CONFIG.service.safety.battery_low_pct - 1.0
    d = s.step(inputs(DT, ground(), battery_pct=low))         # crossed before the autopilot is in GUIDED
    assert not d.in_control and any("battery low" in x.text for x in d.texts)
    requests = []
    for k in range(2, 6):                                     # now GUIDED and climbing: ours
        d = s.step(inputs(k * DT, air("GUIDED", height_m=1.0), battery_pct=low))
        requests += d.requests
    assert SetMode(CONFIG.service.safety.hold_mode) in requests   # deck never seen: hold, do not fly on
    assert s.suspended and not d.in_control and d.setpoint is None


def test_a_vehicle_armed_by_hand_on_the_deck_is_not_disarmed():
    s = supervisor()
    s.start(0.0, ground())
    for k in range(60):
        assert not s.step(inputs(k * DT, ground("LOITER", armed=True))).requests


def test_stopping_in_flight_holds_and_stopping_on_the_ground_asks_nothing():
    s = supervisor()
    s.start(0.0, air())
    d = s.stop(DT, air(), "signal SIGTERM")
    assert d.requests == (SetMode("BRAKE"),) and d.texts[0].text == "signal SIGTERM: switching to BRAKE"
    s = supervisor()
    s.start(0.0, ground())
    assert not s.stop(DT, ground(), "signal SIGTERM").requests


def test_a_restart_in_the_air_outside_guided_waits_for_the_pilot():
    s = supervisor()
    d = s.start(0.0, air("LOITER"))
    assert not d.in_control and s.suspended and d.texts[0].text == "airborne at start: waiting for takeoff signal"
    assert s.step(inputs(DT, air("LOITER"))).setpoint is None


def test_operator_commands_are_taken_only_from_the_configured_senders():
    s = supervisor()
    s.start(0.0, ground())
    stranger = OperatorCommand(Signal.TAKEOFF, source=(77, 190))
    d = s.step(StepInputs(0.0, ground(), Health(), None, (stranger,)))
    assert [(a.result, a.reason) for a in d.acks] == [(AckResult.DENIED, "sender 77/190 may not command")]
    assert d.state == State.LANDED and not d.requests and s.refused_senders == 1
    d = s.step(StepInputs(DT, ground(), Health(), None, (OperatorCommand(Signal.TAKEOFF, source=(255, 190)),)))
    assert d.acks[0].result == AckResult.ACCEPTED and d.state == State.TAKING_OFF


def test_on_attitude_targets_guided_nogps_is_the_companions_and_a_camera_hold_lands_instead_of_brake():
    s = supervisor()
    s.start(0.0, air())
    s.pipeline.mission.state = State.TRACKING                 # tracking the deck (last seen just now)
    s.pipeline.mission.m.last_seen_t, s.pipeline.mission.m.ready_to_land = 0.0, True
    lost = dict(ekf_problem="EKF not healthy (flags 0x1a7, variances at failsafe level)")
    d = s.step(inputs(DT, air(), **lost))
    assert d.state == State.LANDING and SetMode("GUIDED_NOGPS") in d.requests
    assert d.in_control and d.setpoint is None and d.attitude is not None
    d = s.step(inputs(2 * DT, air("GUIDED_NOGPS"), **lost))   # the mode taken: still ours, still on attitude
    assert d.in_control and d.attitude is not None and not any("pilot" in x.text for x in d.texts)
    d = s.step(inputs(3 * DT, air("GUIDED_NOGPS"), frame_age_s=CONFIG.service.safety.camera_hold_after_s + 0.1,
                      **lost))
    assert SetMode("LAND") in d.requests and not d.in_control  # BRAKE needs the position the EKF has lost


def test_guided_nogps_chosen_by_a_pilot_is_not_the_companions():
    s = supervisor()
    s.start(0.0, air())
    d = s.step(inputs(DT, air("GUIDED_NOGPS")))
    assert not d.in_control and d.setpoint is None and d.attitude is None
    assert any("pilot has control" in x.text for x in d.texts)
