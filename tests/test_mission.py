"""Every transition of the mission state machine (section 3.1, Figure 2)."""

import math

import pytest

from companion.core.control import ControlConfig
from companion.core.mission import (
    LANDED_IN_AIR, LANDED_ON_GROUND, MODE_GUIDED, BackOff, Contact, Mission, MissionConfig, MissionInputs, PlatformLost, Signal,
    State,
)
from companion.core.autopilot_profile import PX4
from companion.core.requests import SetMode, Takeoff

CONTROL = ControlConfig()
AIR = dict(armed=True, mode=MODE_GUIDED, landed_state=LANDED_IN_AIR)


def inputs(t, **kw) -> MissionInputs:
    base = dict(t=t, signals=frozenset(), seen=True, measured_error_m=0.05, height_m=4.0, range_m=4.0, range_min_m=0.0,
                alt_above_home_m=4.0, armed=True, mode=MODE_GUIDED, landed_state=LANDED_IN_AIR,
                v_uav_world=(0.5, 0.0), v_platform_world=(0.5, 0.0))
    base.update(kw)
    if "signals" in kw:
        base["signals"] = frozenset(kw["signals"])
    return MissionInputs(**base)


def mission(state=State.TRACKING, **cfg) -> Mission:
    m = Mission(MissionConfig(**cfg), CONTROL, state)
    m.m.last_seen_t = 0.0
    m.m.ready_to_land = state in (State.TRACKING, State.LANDING)
    return m


def test_takeoff_asks_for_guided_then_arming_then_nav_takeoff():
    m = Mission(MissionConfig(), CONTROL)
    ground = dict(seen=False, height_m=0.0, range_m=0.01, alt_above_home_m=0.0, landed_state=LANDED_ON_GROUND)
    out = m.step(inputs(0.0, signals={Signal.TAKEOFF}, armed=False, mode="STABILIZE", **ground))
    assert out.state == State.TAKING_OFF
    assert [r.kind for r in out.requests] == ["set_mode"] and out.requests[0] == SetMode("GUIDED")
    assert out.vz_mps is None                               # no setpoints before the vehicle is airborne
    out = m.step(inputs(0.1, armed=False, **ground))
    assert [r.kind for r in out.requests] == ["arm"]
    out = m.step(inputs(0.2, **ground))
    assert list(out.requests) == [Takeoff(4.0)]
    # Not repeated while the motors spool up on the deck (ON_GROUND for 2-3 s on ArduCopter), then repeated.
    assert all(m.step(inputs(t, **ground)).requests == () for t in (0.3, 1.3, 2.3, 5.1))
    assert [r.kind for r in m.step(inputs(5.3, **ground)).requests] == ["takeoff"]


def test_airborne_takeoff_climbs_at_1_mps_following_the_platform_once_seen_or_estimated():
    m = Mission(MissionConfig(), CONTROL, State.TAKING_OFF)
    out = m.step(inputs(1.0, seen=False, height_m=1.0, alt_above_home_m=1.0, v_platform_world=None))
    assert out.vz_mps == -1.0 and not out.horizontal
    out = m.step(inputs(1.1, seen=True, height_m=1.1, alt_above_home_m=1.1))
    assert out.vz_mps == -1.0 and out.horizontal
    estimated = Mission(MissionConfig(), CONTROL, State.TAKING_OFF)      # from the ride on the deck, unseen yet
    assert estimated.step(inputs(1.0, seen=False, height_m=1.0, alt_above_home_m=1.0)).horizontal


def test_nominal_height_reached_switches_to_tracking():
    m = Mission(MissionConfig(), CONTROL, State.TAKING_OFF)
    m.step(inputs(1.0, height_m=2.0))
    assert m.step(inputs(2.0, height_m=3.9)).state == State.TRACKING


def test_nominal_height_without_ever_seeing_the_platform_relocalizes():
    m = Mission(MissionConfig(), CONTROL, State.TAKING_OFF)
    assert m.step(inputs(5.0, seen=False, height_m=4.0)).state == State.RELOCALIZING


def test_tracking_holds_the_nominal_height():
    m = mission()
    assert m.step(inputs(0.1, height_m=3.5)).vz_mps < 0       # too low: climb (negative is up)
    assert m.step(inputs(0.2, height_m=4.5)).vz_mps > 0


def test_land_signal_starts_landing_at_0_3_mps_then_2_mps_below_0_7_m():
    m = mission()
    out = m.step(inputs(0.1, signals={Signal.LAND}))
    assert out.state == State.LANDING and out.vz_mps == 0.3 and out.horizontal
    assert m.step(inputs(0.2, height_m=0.6, range_m=0.6)).vz_mps == 2.0


def test_a_gps_lost_in_the_air_lands_at_once_and_faster_with_the_gate_kept():
    # The EKF dead-reckons about 7 s, then its failsafe lands wherever the vehicle is (real SITL: 8.2 s); the
    # paper's 0.3 m/s takes 11 s from 4 m. gps_loss_descent_mps 0 (the dataclass, `paper`): no such rule.
    assert mission().step(inputs(0.1, gps_lost=True)).state == State.TRACKING
    m = Mission(MissionConfig(gps_loss_descent_mps=1.0),
                ControlConfig(descent_full_error_m=0.15, descent_hold_error_m=0.3), State.TRACKING)   # default's gate
    m.m.last_seen_t, m.m.ready_to_land = 0.0, True
    out = m.step(inputs(0.1, gps_lost=True))
    assert out.state == State.LANDING and out.vz_mps == 1.0 and out.horizontal
    assert m.step(inputs(0.2, gps_lost=True, measured_error_m=0.225)).vz_mps == pytest.approx(0.5)  # the gate
    assert m.step(inputs(0.3, gps_lost=True, height_m=0.6, range_m=0.6)).vz_mps == 2.0             # below the switch
    assert m.step(inputs(0.4, height_m=3.0, range_m=3.0)).vz_mps == 0.3                            # the GPS back


def test_an_ekf_lost_in_the_air_flies_attitude_in_guided_nogps_and_lands_at_once_until_landed():
    assert not mission().step(inputs(0.1, ekf_lost=True)).attitude          # ekf_loss_attitude_landing off: nothing
    m = mission(ekf_loss_attitude_landing=True)
    out = m.step(inputs(0.1, ekf_lost=True))
    assert out.attitude and out.state == State.LANDING and out.horizontal
    assert [str(e) for e in out.events][0] == "EKF lost: flying on the camera alone, attitude targets in GUIDED_NOGPS"
    assert list(out.requests) == [SetMode("GUIDED_NOGPS")]
    assert m.step(inputs(0.2, ekf_lost=True)).requests == ()                # asked again only after request_retry_s
    assert list(m.step(inputs(1.2, ekf_lost=True)).requests) == [SetMode("GUIDED_NOGPS")]
    # In the mode, the EKF back: still on attitude until the landing is over (latched), no more requests.
    out = m.step(inputs(1.3, mode="GUIDED_NOGPS"))
    assert out.attitude and out.requests == () and out.state == State.LANDING
    # The operator's abort: tracking on attitude, landing again only once at the tracking height.
    out = m.step(inputs(1.4, mode="GUIDED_NOGPS", ekf_lost=True, height_m=2.0, range_m=2.0, signals={Signal.ABORT}))
    assert out.state == State.TRACKING and out.attitude
    assert m.step(inputs(1.5, mode="GUIDED_NOGPS", ekf_lost=True, height_m=2.0, range_m=2.0)).state == State.TRACKING
    assert m.step(inputs(1.6, mode="GUIDED_NOGPS", ekf_lost=True)).state == State.LANDING     # at height again
    # Down on the deck: the autopilot's ON_GROUND is the touchdown (contact needs no stale EKF speeds), and the
    # latch ends there.
    low = dict(mode="GUIDED_NOGPS", ekf_lost=True, seen=False, height_m=0.1, range_m=0.1, landed_state=LANDED_ON_GROUND,
               v_uav_world=None, v_platform_world=None, vz_uav_mps=None)
    out = m.step(inputs(2.0, **low))
    assert out.state == State.LANDED and not out.attitude and not m.attitude


def test_on_attitude_targets_the_deck_lost_at_the_ceiling_hands_over_to_land_and_asks_for_nothing_else():
    m = mission(ekf_loss_attitude_landing=True)
    m.step(inputs(0.1, ekf_lost=True))                                       # attitude flight, landing
    lost = dict(mode="GUIDED_NOGPS", ekf_lost=True, seen=False, measured_error_m=None)
    assert m.step(inputs(1.0, **lost)).state == State.RELOCALIZING
    out = m.step(inputs(20.0, height_m=10.0, range_m=10.0, **lost))          # at the ceiling, nothing seen
    assert list(out.requests) == [SetMode("LAND")] and out.attitude
    assert m.step(inputs(21.5, height_m=10.0, range_m=10.0, **{**lost, "mode": "LAND"})).requests == ()


def test_an_ekf_lost_while_taking_off_or_on_an_autopilot_without_an_attitude_mode_is_left_to_its_failsafe():
    m = Mission(MissionConfig(ekf_loss_attitude_landing=True), CONTROL, State.TAKING_OFF)
    assert not m.step(inputs(0.1, ekf_lost=True, height_m=2.0, alt_above_home_m=2.0)).attitude
    px4 = Mission(MissionConfig(ekf_loss_attitude_landing=True), CONTROL, State.TRACKING, PX4)
    px4.m.last_seen_t, px4.m.ready_to_land = 0.0, True
    out = px4.step(inputs(0.1, ekf_lost=True, mode="OFFBOARD"))
    assert not out.attitude and out.state == State.TRACKING


def test_loss_for_more_than_half_a_second_relocalizes_from_tracking_and_landing():
    for state in (State.TRACKING, State.LANDING):
        m = mission(state)
        assert m.step(inputs(0.4, seen=False)).state == state
        out = m.step(inputs(0.6, seen=False))
        assert out.state == State.RELOCALIZING
        assert out.vz_mps == -1.0 and not out.horizontal       # climb, horizontal control off


def test_large_error_close_to_the_deck_relocalizes():
    m = mission(State.LANDING)
    assert m.step(inputs(0.1, range_m=0.9, height_m=0.9, measured_error_m=0.4)).state == State.LANDING
    assert m.step(inputs(0.2, range_m=0.6, height_m=0.6, measured_error_m=0.2)).state == State.LANDING
    assert m.step(inputs(0.3, range_m=0.6, height_m=0.6, measured_error_m=0.3)).state == State.RELOCALIZING


def test_the_gated_descent_holds_while_off_the_centre_and_enters_the_final_descent_only_near_it():
    gated = ControlConfig(descent_full_error_m=0.15, descent_hold_error_m=0.3)
    m = Mission(MissionConfig(final_descent=True), gated, State.LANDING)
    m.m.last_seen_t = 0.0
    low = dict(height_m=0.9, range_m=0.9, final_entry_m=1.0)     # above the abort rule's 0.7 m
    out = m.step(inputs(0.1, measured_error_m=0.3, **low))
    assert out.state == State.LANDING and out.vz_mps == 0.0 and m.m.final_deadline is None
    out = m.step(inputs(0.2, seen=False, measured_error_m=None, **low))     # the last error still holds it
    assert out.vz_mps == 0.0 and m.m.final_deadline is None
    out = m.step(inputs(0.3, measured_error_m=0.1, **low))
    assert out.vz_mps == 0.3 and m.m.final_deadline is not None
    assert m.step(inputs(0.35, measured_error_m=0.3, **low)).vz_mps == 0.0    # in the final descent too


def test_backing_off_below_the_whole_deck_height_climbs_tracking_instead_of_aborting_then_commits_again():
    gated = ControlConfig(descent_full_error_m=0.15, descent_hold_error_m=0.3, descent_backoff_mps=0.5)
    m = Mission(MissionConfig(final_descent=True, landing_error_max_m=0.35, landing_error_persist_s=0.1), gated,
                State.LANDING)
    m.m.last_seen_t = 0.0
    entry = dict(final_entry_m=0.9)
    m.step(inputs(0.0, height_m=0.6, range_m=0.6, measured_error_m=0.1, **entry))
    assert m.m.final_deadline is not None                                     # in the final descent
    out = m.step(inputs(0.1, height_m=0.6, range_m=0.6, measured_error_m=0.4, **entry))
    assert out.vz_mps == -0.5 and out.horizontal and out.state == State.LANDING
    assert [type(e) for e in out.events] == [BackOff] and m.m.final_deadline is None
    for t in (0.2, 0.3, 0.4):    # the error rule's 0.35 m and the ray on the ground beside the deck: no abort
        out = m.step(inputs(t, height_m=0.5 + t / 2, range_m=1.0 + t / 2, measured_error_m=0.45,
                            on_ground_reading=True, **entry))
        assert out.state == State.LANDING and out.vz_mps == -0.5 and out.events == ()
    for t in (0.5, 0.8, 1.1):    # clipped, unseen: expected below the whole-deck height
        assert m.step(inputs(t, seen=False, measured_error_m=None, height_m=0.85, range_m=0.85, **entry)).vz_mps == -0.5
    out = m.step(inputs(1.2, measured_error_m=0.35, height_m=0.92, range_m=0.92, **entry))
    assert out.vz_mps == 0.0 and out.state == State.LANDING                   # the whole deck in view: hold there
    out = m.step(inputs(1.3, measured_error_m=0.1, height_m=0.92, range_m=0.92, **entry))
    assert out.vz_mps == 0.3 and m.m.final_deadline is None                   # descending again, full rate
    out = m.step(inputs(1.6, measured_error_m=0.1, height_m=0.85, range_m=0.85, **entry))
    assert m.m.final_deadline is not None                                     # committed again


def test_backing_off_ends_in_the_loss_rule_when_the_deck_stays_unseen_above_the_whole_deck_height():
    gated = ControlConfig(descent_full_error_m=0.15, descent_hold_error_m=0.3, descent_backoff_mps=0.5)
    m = Mission(MissionConfig(final_descent=True), gated, State.LANDING)
    m.m.last_seen_t = 0.0
    m.step(inputs(0.0, height_m=0.6, range_m=0.6, measured_error_m=0.4, final_entry_m=0.9))
    assert m.m.backing_off
    gone = dict(seen=False, measured_error_m=None, height_m=1.0, range_m=1.0, final_entry_m=0.9)
    assert m.step(inputs(0.4, **gone)).state == State.LANDING
    assert m.step(inputs(0.6, **gone)).state == State.RELOCALIZING


def test_no_contact_while_backing_off_the_edge_of_the_deck_that_came_up_under_the_uav():
    gated = ControlConfig(descent_full_error_m=0.15, descent_hold_error_m=0.3, descent_backoff_mps=0.5)
    m = Mission(MissionConfig(final_descent=True), gated, State.LANDING)
    m.m.last_seen_t = 0.0
    m.step(inputs(0.0, height_m=0.5, range_m=0.5, measured_error_m=0.45, final_entry_m=0.9))
    assert m.m.backing_off                                   # begun 0.5 m above the deck; its lag carries it on down
    edge = dict(height_m=0.05, range_m=0.05, final_entry_m=0.9, vz_uav_mps=0.0, on_deck_reading=True)
    for t in (0.1, 0.2, 0.4, 0.6):                # low, still and on the deck by the altitude: all but centred
        out = m.step(inputs(t, measured_error_m=0.45, **edge))
        assert out.vz_mps == -0.5 and not any(isinstance(e, Contact) for e in out.events)
    assert m.m.contact_t is None
    m.step(inputs(0.7, measured_error_m=0.1, **edge))                         # centred: the same touch is one
    assert m.m.contact_t is not None


def test_no_back_off_begins_just_above_the_deck_where_the_error_cannot_be_measured_and_a_climb_comes_too_late():
    gated = ControlConfig(descent_full_error_m=0.15, descent_hold_error_m=0.3, descent_backoff_mps=0.5,
                          descent_backoff_above_m=0.4)
    m = Mission(MissionConfig(final_descent=True, landing_error_max_m=0.35), gated, State.LANDING)
    m.m.last_seen_t = 0.0
    out = m.step(inputs(0.0, height_m=0.2, range_m=0.2, measured_error_m=0.3, final_entry_m=0.9))
    assert out.vz_mps == 0.0 and not m.m.backing_off                  # the gate's hold, as without a back-off
    low = dict(height_m=0.05, range_m=0.05, final_entry_m=0.9, vz_uav_mps=0.0, on_deck_reading=True)
    for t in (0.1, 0.2, 0.3, 0.45):
        m.step(inputs(t, measured_error_m=0.3, **low))
    assert m.m.contact_t is not None                                  # and the touch is a contact


def test_a_negative_back_off_rate_is_refused():
    with pytest.raises(ValueError, match="descent_backoff_mps"):
        ControlConfig(descent_backoff_mps=-0.5)
    with pytest.raises(ValueError, match="descent_backoff_above_m"):
        ControlConfig(descent_backoff_above_m=math.nan)


def test_a_persistence_time_ignores_single_frame_error_spikes_close_to_the_deck():
    m = mission(State.LANDING, landing_error_persist_s=0.1)
    spike = dict(range_m=0.6, height_m=0.6, measured_error_m=0.4)
    assert m.step(inputs(0.00, **spike)).state == State.LANDING
    assert m.step(inputs(0.05, range_m=0.6, height_m=0.6, measured_error_m=0.2)).state == State.LANDING
    assert m.step(inputs(0.10, **spike)).state == State.LANDING                  # the spike was reset
    assert m.step(inputs(0.15, seen=False, range_m=0.6, height_m=0.6, measured_error_m=None)).state == State.LANDING
    assert m.step(inputs(0.19, **spike)).state == State.LANDING                  # 0.09 s high: not yet
    assert m.step(inputs(0.20, **spike)).state == State.RELOCALIZING              # 0.1 s high, a gap in between


def test_relocalizing_returns_to_tracking_when_seen_and_lands_only_after_reaching_4_m_again():
    m = mission(State.RELOCALIZING)
    assert m.step(inputs(1.0, seen=True, height_m=2.0)).state == State.TRACKING
    assert m.step(inputs(1.1, signals={Signal.LAND}, height_m=2.5)).state == State.TRACKING   # not yet
    m.step(inputs(1.2, height_m=4.0))
    assert m.step(inputs(1.3, signals={Signal.LAND}, height_m=4.0)).state == State.LANDING


def test_relocalizing_follows_the_decks_estimate_for_the_follow_time_then_climbs_where_it_is():
    m = mission(State.TRACKING, relocalize_follow_s=3.0)
    assert m.step(inputs(0.6, seen=False)).state == State.RELOCALIZING     # last seen at 0
    for t in (0.7, 2.0, 3.0):
        out = m.step(inputs(t, seen=False, height_m=4.0 + t))
        assert out.state == State.RELOCALIZING and out.horizontal and out.vz_mps == -1.0
    out = m.step(inputs(3.1, seen=False, height_m=7.1))
    assert not out.horizontal and out.vz_mps == -1.0                     # the estimate is too old now
    assert not mission(State.RELOCALIZING, relocalize_follow_s=3.0).step(
        inputs(1.0, seen=False, v_platform_world=None)).horizontal       # nothing to follow without an estimate


def test_relocalizing_stops_following_at_the_ceiling():
    m = mission(State.RELOCALIZING, relocalize_follow_s=30.0, relocalize_ceiling_m=8.0)
    out = m.step(inputs(1.0, seen=False, height_m=8.1))
    assert out.lost and out.vz_mps == 0.0 and not out.horizontal


@pytest.mark.parametrize("value", [-1.0, math.inf, math.nan])
def test_a_follow_time_that_is_not_zero_or_more_seconds_is_refused(value):
    with pytest.raises(ValueError, match="relocalize_follow_s"):
        MissionConfig(relocalize_follow_s=value)


def test_relocalization_ceiling_holds_and_reports_lost():
    m = mission(State.RELOCALIZING, relocalize_ceiling_m=8.0)
    out = m.step(inputs(1.0, seen=False, height_m=8.1))
    assert out.lost and out.vz_mps == 0.0
    assert PlatformLost() in out.events
    out = m.step(inputs(2.0, seen=True, height_m=8.1))
    assert out.state == State.TRACKING and not out.lost


def test_touchdown_on_a_deck_moving_at_constant_speed():
    m = mission(State.LANDING)
    deck = dict(seen=False, range_m=0.01, height_m=0.01, v_uav_world=(0.5, 0.02), v_platform_world=(0.5, 0.0))
    out = m.step(inputs(1.0, **deck))
    assert out.state == State.LANDING and out.ride                       # low, not yet persistently: riding, no stop
    assert m.step(inputs(1.4, **deck)).state == State.LANDING            # the autopilot's land detector is not done
    out = m.step(inputs(2.0, landed_state=LANDED_ON_GROUND, **deck))
    assert out.state == State.LANDED
    assert [r.kind for r in out.requests] == ["disarm"]                  # at once: stay on the deck


def test_contact_without_the_autopilots_landed_state_climbs_off_after_the_confirm_time_and_lands_again():
    m = mission(State.LANDING, touchdown_confirm_s=5.0)
    deck = dict(seen=False, range_m=0.01, height_m=0.01, v_uav_world=(0.5, 0.02), v_platform_world=(0.5, 0.0))
    m.step(inputs(1.0, **deck))
    out = m.step(inputs(1.4, **deck))                                    # contact from here on
    assert any(str(e).startswith("contact") for e in out.events)
    for t in (2.0, 4.0, 6.3):                                            # riding the deck, pressing down
        out = m.step(inputs(t, **deck))
        assert out.state == State.LANDING and out.ride and out.vz_mps > 0
    out = m.step(inputs(6.5, **deck))                                    # 5.1 s after contact, still no ON_GROUND
    assert out.state == State.TRACKING and out.vz_mps < 0 and out.horizontal and not out.ride
    assert any("no ON_GROUND 5 s after contact" in str(e) for e in out.events)
    out = m.step(inputs(8.0, height_m=CONTROL.tracking_height_m, range_m=CONTROL.tracking_height_m))
    out = m.step(inputs(8.1, signals={Signal.LAND}, height_m=CONTROL.tracking_height_m,
                        range_m=CONTROL.tracking_height_m))
    assert out.state == State.LANDING                                    # back at height, it lands again


def test_a_surface_under_the_rangefinder_that_never_gives_a_contact_climbs_off_after_the_confirm_time():
    # The deck's estimate went stale while the deck was too close to be seen: its speed (2.5 m/s) never matches
    # the UAV's (0.5 m/s, carried by the deck), so no contact; the landing must not wait on the deck for ever.
    m = mission(State.LANDING, touchdown_confirm_s=5.0)
    deck = dict(seen=False, range_m=0.01, height_m=0.01, vz_uav_mps=0.0, v_uav_world=(0.5, 0.0),
                v_platform_world=(2.5, 0.0))
    for t in (1.0, 2.0, 4.0, 5.9):
        out = m.step(inputs(t, **deck))
        assert out.state == State.LANDING and out.ride and not any(str(e).startswith("contact") for e in out.events)
    out = m.step(inputs(6.1, **deck))                                    # 5.1 s on the surface
    assert out.state == State.TRACKING and out.vz_mps < 0 and out.horizontal and not out.ride
    assert any("the rangefinder on a surface for 5 s without a contact" in str(e) for e in out.events)
    # With the autopilot landed (ON_GROUND) a climb cannot lift it off in GUIDED: the landing ends there.
    m = mission(State.LANDING, touchdown_confirm_s=5.0)
    for t in (1.0, 2.0, 5.9):
        assert m.step(inputs(t, landed_state=LANDED_ON_GROUND, **deck)).state == State.LANDING
    out = m.step(inputs(6.1, landed_state=LANDED_ON_GROUND, **deck))
    assert out.state == State.LANDED and [r.kind for r in out.requests] == ["disarm"]


def test_contact_on_a_deck_stopped_at_a_corner_trusts_the_altitude_over_the_stale_speed_of_the_estimate():
    # The square's corner: the deck stops to turn while the estimate, unseen this close, keeps its 1 m/s.
    stale = dict(seen=False, range_m=0.01, height_m=0.01, vz_uav_mps=0.0, v_uav_world=(0.0, 0.0),
                 v_platform_world=(1.0, 0.0))
    for on_deck_reading, contact in ((False, False), (True, True)):
        m = mission(State.LANDING)
        m.step(inputs(1.0, on_deck_reading=on_deck_reading, **stale))
        out = m.step(inputs(1.4, on_deck_reading=on_deck_reading, **stale))
        assert any(str(e).startswith("contact") for e in out.events) == contact


def test_contact_on_a_turning_deck_trusts_the_speed_not_the_stale_direction_of_the_estimate():
    m = mission(State.LANDING)
    # Unseen on the deck, the estimate still points where the deck went 3 s ago (0.25 rad at 0.083 rad/s).
    deck = dict(seen=False, range_m=0.01, height_m=0.01, vz_uav_mps=0.0, v_uav_world=(1.0, 0.0),
                v_platform_world=(math.cos(0.35), math.sin(0.35)))
    m.step(inputs(1.0, **deck))
    out = m.step(inputs(1.4, **deck))
    assert any(isinstance(e, Contact) for e in out.events)


def test_disarmed_by_the_autopilot_on_the_ground_during_landing_ends_the_landing():
    m = mission(State.LANDING)
    out = m.step(inputs(1.0, seen=False, range_m=0.2, height_m=0.0, armed=False, landed_state=LANDED_ON_GROUND))
    assert out.state == State.LANDED and out.vz_mps is None
    assert "disarmed" in str(out.events[-1])


def test_touchdown_refused_when_the_uav_is_not_moving_with_the_platform():
    m = mission(State.LANDING)
    ground = dict(seen=False, range_m=0.01, height_m=0.01, landed_state=LANDED_ON_GROUND,
                  v_uav_world=(0.0, 0.0), v_platform_world=(0.5, 0.0))
    m.step(inputs(1.0, **ground))
    assert m.step(inputs(2.0, **ground)).state == State.LANDING


def test_the_loss_timer_is_suspended_on_the_deck():
    m = mission(State.LANDING)
    out = m.step(inputs(3.0, seen=False, range_m=0.01, height_m=0.01))
    assert out.state == State.LANDING


def test_abort_during_landing_goes_back_to_tracking():
    m = mission(State.LANDING)
    out = m.step(inputs(0.1, signals={Signal.ABORT}, height_m=2.0, range_m=2.0))
    assert out.state == State.TRACKING and out.vz_mps < 0


def test_landed_keeps_asking_to_disarm_while_armed_on_the_ground():
    m = Mission(MissionConfig(), CONTROL)
    out = m.step(inputs(0.0, landed_state=LANDED_ON_GROUND, seen=False, range_m=0.01))
    assert [r.kind for r in out.requests] == ["disarm"]
    assert out.vz_mps is None


def test_no_relocalization_while_the_autopilot_reports_landed():
    m = mission(State.LANDING)
    out = m.step(inputs(3.0, seen=False, range_m=None, height_m=0.0, landed_state=LANDED_ON_GROUND))
    assert out.state in (State.LANDING, State.LANDED)
