"""The last metre: the final-descent rule, contact and touchdown from real sensors (rangefinder minima,
mounting offsets, the autopilot's late land detector), and a closed loop on the mock with those limits."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config import load_config
from companion.core.autopilot_profile import ARDUPILOT, PX4
from companion.core.control import ControlConfig
from companion.core.geometry import CameraModel, whole_deck_fits_below_m
from companion.core.mission import (LANDED_IN_AIR, LANDED_ON_GROUND, MODE_GUIDED, Contact, FinalDescent, Mission,
                                    MissionConfig, MissionInputs, State)
from companion.core.pipeline import Observation, Pipeline, Telemetry
from companion.core.requests import Disarm
from companion.core.supervisor import Health, StepInputs, Supervisor
from companion.core.cycle_mission import CycleConfig
from sitl_mock.lab.harness import LockstepFlight
from sitl_mock.sim.scenario import Scenario

CONTROL = ControlConfig()
FINAL = MissionConfig(final_descent=True, touchdown_needs_landed_state=True)
ENTRY_M = 0.73
DT = 1.0 / 60.0


def landing(config: MissionConfig = FINAL) -> Mission:
    m = Mission(config, CONTROL, State.LANDING)
    m.m.last_seen_t = 0.0
    return m


def step(m: Mission, t: float, height_m: float, seen: bool = False, range_m: float | None = None,
         range_min_m: float = 0.2, vz: float = 0.5, landed_state: int = LANDED_IN_AIR, ground: bool = False):
    reading = max(height_m, range_min_m) if range_m is None else range_m
    return m.step(MissionInputs(
        t=t, signals=frozenset(), seen=seen, measured_error_m=0.05 if seen else None, height_m=max(height_m, 0.0),
        range_m=reading, range_min_m=range_min_m, alt_above_home_m=height_m, armed=True, mode=MODE_GUIDED,
        landed_state=landed_state, v_uav_world=(0.5, 0.0), v_platform_world=(0.5, 0.0), vz_uav_mps=vz,
        final_entry_m=ENTRY_M, on_ground_reading=ground))


def test_the_entry_height_is_where_the_whole_deck_stops_fitting_in_the_view():
    camera = CameraModel()                    # 640x480, 100 deg horizontal, 0.15 m forward of the body origin
    aligned, turned = whole_deck_fits_below_m(camera, 1.0, 0.0), whole_deck_fits_below_m(camera, 1.0, math.pi / 4)
    assert aligned == pytest.approx(0.73, abs=0.005) and turned == pytest.approx(0.96, abs=0.005)
    # Just above it the corners are inside the image, just below one is out: checked by projecting them.
    assert whole_deck_fits_below_m(camera, 2.0, 0.0) == pytest.approx(2 * aligned - 0.15 / math.tan(
        math.atan(240 / (320 / math.tan(math.radians(50))))), abs=0.01)


def test_below_the_entry_height_losing_sight_of_the_deck_is_not_a_reason_to_climb():
    m = landing()
    t = 0.0
    for h in np.arange(1.2, ENTRY_M, -0.3 * DT):           # seen while the whole deck is in view
        t += DT
        step(m, t, h, seen=True, vz=0.3)
    events = []
    for k in range(int(0.8 / DT)):                          # 0.8 s unseen, descending: past the 0.5 s loss rule
        t += DT
        out = step(m, t, ENTRY_M - 0.5 * k * DT)
        events += out.events
        assert out.state == State.LANDING and out.vz_mps > 0
    assert any(isinstance(e, FinalDescent) for e in events)
    assert t - m.m.last_seen_t > MissionConfig().loss_timeout_s


def test_the_paper_keeps_its_half_second_loss_rule_down_to_the_deck():
    m = landing(MissionConfig())
    step(m, 0.0, 0.6, seen=True)
    assert step(m, 0.6, 0.3).state == State.RELOCALIZING


@pytest.mark.parametrize("range_min_m", [0.0, 0.1, 0.2, 0.3])
@pytest.mark.parametrize("mount_m", [0.0, 0.05, 0.1])
def test_contact_with_rangefinder_minima_and_mounting_offsets_then_touchdown_at_on_ground(range_min_m, mount_m):
    m = landing(dataclasses.replace(FINAL, touchdown_range_m=mount_m + 0.1))
    t, h = 0.0, 0.6
    while h > 0:                                            # descending at 0.5 m/s: no contact yet
        t += DT
        out = step(m, t, h, range_m=max(h + mount_m, range_min_m), range_min_m=range_min_m)
        assert out.state == State.LANDING and not any(isinstance(e, Contact) for e in out.events)
        h -= 0.5 * DT
    on_deck = max(mount_m, range_min_m)                     # what the sensor reports resting on the deck
    contact_t = None
    for k in range(int(1.75 / DT)):                         # ArduCopter's land detector: about 1.75 s
        t += DT
        out = step(m, t, 0.0, range_m=on_deck, range_min_m=range_min_m, vz=0.0)
        assert out.state == State.LANDING and out.vz_mps >= 0      # never a climb off the deck
        if any(isinstance(e, Contact) for e in out.events):
            contact_t = t
        if contact_t is not None:
            assert out.ride and out.vz_mps == FINAL.touchdown_press_mps and not out.requests
    assert contact_t is not None and contact_t - (t - 1.75) <= FINAL.touchdown_persist_s + 2 * DT
    out = step(m, t + DT, 0.0, range_m=on_deck, range_min_m=range_min_m, vz=0.0, landed_state=LANDED_ON_GROUND)
    assert out.state == State.LANDED and Disarm() in out.requests


def test_no_contact_in_the_expected_time_aborts_the_final_descent():
    m = landing()
    out = step(m, 0.0, ENTRY_M - 0.01)
    (final,) = [e for e in out.events if isinstance(e, FinalDescent)]
    t, events = 0.0, []
    while t < final.contact_within_s + DT:                  # held up (say on a post), never reaching the deck
        t += DT
        out = step(m, t, 0.5, vz=0.0)
        events += out.events
        assert (out.state == State.LANDING) == (t <= final.contact_within_s)
    assert out.state == State.RELOCALIZING and out.vz_mps < 0
    assert "no contact" in str(events[-1])


def test_the_expected_time_counts_the_autopilot_s_vertical_acceleration():
    """From 0.3 m/s, 0.7 m at 1 m/s^2 towards 2 m/s take (sqrt(0.09 + 1.4) - 0.3) / 1 = 0.92 s, not 0.35 s."""
    plain = step(landing(), 0.0, 0.7).events
    shaped = step(landing(dataclasses.replace(FINAL, final_vertical_accel_mps2=1.0)), 0.0, 0.7).events
    (a,), (b,) = ([e for e in events if isinstance(e, FinalDescent)] for events in (plain, shaped))
    assert a.contact_within_s == pytest.approx(0.35 + FINAL.final_contact_margin_s)
    assert b.contact_within_s == pytest.approx(math.sqrt(0.09 + 1.4) - 0.3 + FINAL.final_contact_margin_s)


@pytest.mark.parametrize("wait_max_s", [0.0, 1.0, 5.0])
def test_the_gate_s_hold_moves_the_deadline_on_up_to_its_cap(wait_max_s):
    """A final descent held by the gate (error 0.3 m: rate 0) waits for it, but no longer than the cap."""
    gated = dataclasses.replace(CONTROL, descent_full_error_m=0.15, descent_hold_error_m=0.3)   # as `default`
    m = Mission(dataclasses.replace(FINAL, final_gate_wait_max_s=wait_max_s), gated, State.LANDING)
    m.m.last_seen_t = 0.0
    out = step(m, 0.0, ENTRY_M - 0.01)
    (final,) = [e for e in out.events if isinstance(e, FinalDescent)]
    m.m.last_error_m = 0.3                                        # the last measured error holds the descent
    t = 0.0
    while out.state == State.LANDING and t < 20.0:
        t += DT
        out = step(m, t, 0.5, vz=0.0)
    assert out.state == State.RELOCALIZING and "no contact" in str(out.events[-1])
    assert t == pytest.approx(final.contact_within_s + wait_max_s, abs=2 * DT)


def test_a_reading_that_jumps_to_the_ground_aborts_the_final_descent():
    m = landing()
    step(m, 0.0, ENTRY_M - 0.01)
    assert step(m, DT, 0.6, ground=True).state == State.LANDING          # one reading is not yet evidence
    out = step(m, DT + FINAL.final_ground_persist_s, 0.6, ground=True)
    assert out.state == State.RELOCALIZING and "ground" in str(out.events[-1])


def test_a_view_that_is_mostly_deck_counts_as_seeing_it():
    config = load_config("default")
    pipeline = Pipeline(config, State.LANDING)
    red = np.zeros((480, 640, 3), np.uint8)
    red[:] = (30, 30, 200)                                   # BGR: the deck's red, filling the view
    tel = Telemetry(p_local=(0.0, 0.0, -0.5), v_local=(0.0, 0.0, 0.3), range_m=0.5, range_age_s=0.0,
                    alt_above_home_m=0.5, armed=True, mode=MODE_GUIDED, landed_state=LANDED_IN_AIR)
    command = pipeline.step(Observation(1.0, tel, red))
    assert command.detection is None and pipeline.mission.m.last_seen_t == 1.0
    grass = np.zeros_like(red)
    grass[:] = (40, 120, 40)
    pipeline.step(Observation(1.1, tel, grass))
    assert pipeline.mission.m.last_seen_t == 1.0


def test_preflight_refuses_a_rangefinder_that_cannot_read_the_touchdown():
    config = load_config("default")
    s = Supervisor(config, config.service.safety)
    ground = Telemetry(p_local=(0.0, 0.0, 0.0), range_m=0.5, alt_above_home_m=0.0, landed_state=LANDED_ON_GROUND)
    for range_min_m in (0.0, 0.2, 0.3):
        assert s.preflight(StepInputs(0.0, ground, Health(range_min_m=range_min_m))) == []
    (problem,) = s.preflight(StepInputs(0.0, ground, Health(range_min_m=0.5)))
    assert "cannot tell the touchdown" in problem


def test_closed_loop_with_a_real_rangefinder_minimum_lands_and_never_climbs_off_after_contact():
    scenario = Scenario()
    sensors = scenario.world.sensors
    assert sensors.rangefinder_min_m == 0.2 and scenario.autopilot.land_detect_s == pytest.approx(1.75)
    flight = LockstepFlight(scenario, load_config("default"), CycleConfig(attempts=2), seed=4, max_sim_s=90.0)
    contacts = 0
    while not flight.finished:
        before = flight.world.contact
        flight.step()
        if before is not None and flight.world.contact is None and flight.autopilot.armed:
            assert flight.state == State.TAKING_OFF, f"left the deck at {flight.world.t:.2f} s in {flight.state}"
        contacts += before is None and flight.world.contact is not None
    result = flight.result()
    assert result.successful_landings == 2 and result.relocalizations == 0
    assert contacts == 2 and all(td.on_deck for td in flight.world.touchdowns)


def test_in_contact_the_uav_rides_with_its_own_velocity_not_the_estimate_of_a_deck_it_cannot_see():
    pipeline = Pipeline(load_config("default"), State.LANDING)
    pipeline.mission.m.last_seen_t = 0.0
    pipeline.mission.m.contact_t = 0.9                      # on the deck since 0.9 s
    grass = np.zeros((480, 640, 3), np.uint8)
    grass[:] = (40, 120, 40)
    yaw = math.radians(30.0)
    tel = Telemetry(yaw=yaw, p_local=(0.0, 0.0, -0.5), v_local=(0.9, 0.4, 0.0), range_m=0.2, range_age_s=0.0,
                    range_min_m=0.2, alt_above_home_m=0.0, armed=True, mode=MODE_GUIDED, landed_state=LANDED_IN_AIR)
    command = pipeline.step(Observation(1.0, tel, grass))
    assert command.state == State.LANDING and command.v_level is not None
    fwd, right, down = command.v_level
    assert (fwd, right) == pytest.approx((0.9 * math.cos(yaw) + 0.4 * math.sin(yaw),
                                          -0.9 * math.sin(yaw) + 0.4 * math.cos(yaw)))
    assert down == MissionConfig().touchdown_press_mps


# Where the held position applies: default on ArduPilot; not PX4 (no such offset), not the paper (velocity only).
HOLD_CASES = pytest.mark.parametrize("config, profile, anchored", [("default", ARDUPILOT, True),
                                                                   ("default", PX4, False), ("paper", ARDUPILOT, False)])


def landing_pipeline(config: str, profile) -> Pipeline:
    pipeline = Pipeline(load_config(config), State.LANDING, profile)
    pipeline.mission.m.last_seen_t = 0.0
    return pipeline


def filled(bgr: tuple[int, int, int]) -> np.ndarray:
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[:] = bgr
    return frame


@HOLD_CASES
def test_in_contact_the_ride_holds_the_uav_where_it_is_on_an_autopilot_that_takes_it(config, profile, anchored):
    # mission.touchdown_hold_position (default's): a BODY_NED position offset anchors ArduCopter's GUIDED position
    # target on the carried UAV, horizontally where it is, vertically the press's distance since contact below it.
    # PX4 has no such offset; the paper's configuration keeps velocity only.
    pipeline = landing_pipeline(config, profile)
    pipeline.mission.m.contact_t = 0.9
    grass = filled((40, 120, 40))
    tel = Telemetry(p_local=(0.0, 0.0, -0.5), v_local=(0.9, 0.4, 0.0), range_m=0.2, range_age_s=0.0,
                    range_min_m=0.2, alt_above_home_m=0.0, armed=True, mode=profile.control_mode,
                    landed_state=LANDED_IN_AIR)
    command = pipeline.step(Observation(1.0, tel, grass))
    assert command.state == State.LANDING and command.v_level is not None
    press = MissionConfig().touchdown_press_mps
    assert (command.anchor.offset if command.anchor else None) == (pytest.approx((0.0, 0.0, press * 0.1)) if anchored else None)


@HOLD_CASES
def test_the_held_position_starts_with_the_final_descent_not_at_the_contact(config, profile, anchored):
    # The change of ArduCopter's GUIDED submode (velocity to position+velocity) sets its velocity integrator to
    # the acceleration it demands then: made in the contact's transient it held up to 15 degrees of lean on the
    # deck. So the anchor (the UAV's own position, nothing below it yet) starts where the final descent does, and
    # not above it.
    pipeline = landing_pipeline(config, profile)
    pipeline.mission.m.last_error_m = 0.05
    deck = filled((0, 0, 230))                              # the view all deck: seen, but no whole deck to measure
    final_descent = pipeline.config.mission.final_descent

    def at(t: float, range_m: float):
        tel = Telemetry(p_local=(0.0, 0.0, -range_m), v_local=(0.3, 0.1, 0.5), range_m=range_m, range_age_s=0.0,
                        range_min_m=0.2, alt_above_home_m=range_m, armed=True, mode=profile.control_mode,
                        landed_state=LANDED_IN_AIR)
        return pipeline.step(Observation(t, tel, deck))

    high = at(0.1, 3.0)
    assert high.state == State.LANDING and high.v_level is not None and high.anchor is None
    low = at(0.2, 0.6)
    assert low.state == State.LANDING and low.v_level is not None and low.v_level[2] > 0.0
    assert any(isinstance(e, FinalDescent) for e in low.events) == final_descent
    assert (low.anchor.offset if low.anchor else None) == ((0.0, 0.0, 0.0) if anchored else None)


def _deck_in_image(camera: CameraModel, size_m: float, yaw: float, offset: tuple[float, float], roll: float,
                   pitch: float, h: float) -> bool:
    """Project the deck's corners one by one (the definition whole_deck_fits_below_m solves in closed form)."""
    from companion.core.geometry import rot_level_body

    R_lb, K = rot_level_body(roll, pitch), camera.matrix()
    c, s = math.cos(yaw), math.sin(yaw)
    for x, y in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        corner = np.array([offset[0] + (c * x - s * y) * size_m / 2, offset[1] + (s * x + c * y) * size_m / 2, h])
        p = camera.rotation_body_cam().T @ (R_lb.T @ corner - np.asarray(camera.mount_body_m))
        if p[2] <= 0:
            return False
        u, v = K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]
        if not (0 <= u <= camera.width - 1 and 0 <= v <= camera.height - 1):
            return False
    return True


def test_the_fit_height_is_the_lowest_grid_height_where_every_corner_is_in_the_image():
    rng = np.random.default_rng(5)
    step = 20.0 / 2**15                                     # the grid: 20 m halved until finer than 1 mm
    for _ in range(200):
        camera = CameraModel(mount_body_m=(rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), 0.0),
                             hfov_rad=math.radians(rng.uniform(60.0, 120.0)))
        args = (rng.uniform(0.3, 2.5), rng.uniform(-4, 4), (rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5)),
                rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4))
        h = whole_deck_fits_below_m(camera, *args)
        if math.isinf(h):
            assert not _deck_in_image(camera, *args, 20.0)
            continue
        assert h / step == pytest.approx(round(h / step), abs=1e-9)
        assert _deck_in_image(camera, *args, h) and _deck_in_image(camera, *args, 20.0)
        assert h == step or not _deck_in_image(camera, *args, h - step)


def test_the_sweep_attempt_that_climbed_off_an_accelerating_deck_lands_when_the_ride_holds_the_uav(tmp_path):
    # beyond_paper attempt 106 (square path at 1.15 m/s, 50 ms link, camera 95 ms): riding with velocity only,
    # GUIDED's lean target wound past 15 degrees on the deck, the land detector never agreed and the UAV climbed
    # off after touchdown_confirm_s. Closed loop, same conditions and seed, both ways.
    from sitl_mock.lab.sweep import fly_attempt, load_sweep

    sweep = load_sweep("beyond_paper")
    velocity_only = tmp_path / "velocity_only.yaml"
    velocity_only.write_text("extends: default\nmission:\n  touchdown_hold_position: false\n")
    before, _ = fly_attempt(sweep, 106, config=str(velocity_only))
    assert (before["outcome"], before["detail"]) == ("no_landing", "aborted after touching the deck")
    after, _ = fly_attempt(sweep, 106)
    assert after["outcome"] == "landed" and after["touchdown_error_m"] < 0.5      # on the 1 m deck
