"""sitl_mock.wire.attach: the camera world for a real ArduCopter SITL.

The unit tests (geometry, clock, truth tracking, touchdown judge) always run.
The SITL test runs only when ARDUPILOT_SITL names an arducopter binary; it
also needs ArduPilot's copter.parm (not in this repository), looked for in
$ARDUPILOT_SITL_PARAMS, next to the binary, and in ../run/ beside the binary's
folder. It starts the SITL with -I0, so TCP 5760-5763 must be free. See
config/ardupilot/README.md.
"""
from __future__ import annotations

import math
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

from sitl_mock.wire.attach import (
    EARTH_RADIUS_M, MAV_LANDED_STATE_ON_GROUND, Attach, DeckState, GeoOrigin, SitlClock, TouchdownJudge,
    TruthTracker, VehiclePose, latlon_to_ne, ne_to_latlon, summary_line)

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------
# lat/lon -> local NED


def test_latlon_to_ne_known_distances():
    n, e = latlon_to_ne(40.0, -3.0, 40.0 + 1e-5, -3.0)
    assert n == pytest.approx(math.radians(1e-5) * EARTH_RADIUS_M) and n == pytest.approx(1.1132, abs=1e-4)
    assert e == 0.0
    n, e = latlon_to_ne(40.0, -3.0, 40.0, -3.0 + 1e-5)
    assert n == 0.0 and e == pytest.approx(1.1132 * math.cos(math.radians(40.0)), abs=1e-4)
    assert latlon_to_ne(40.0, -3.0, 40.0, -3.0) == (0.0, 0.0)


def test_latlon_to_ne_round_trip_and_antimeridian():
    for n0, e0 in ((12.0, -7.5), (-30.0, 0.25), (0.0, 0.0)):
        lat, lon = ne_to_latlon(40.0, -3.0, n0, e0)
        assert latlon_to_ne(40.0, -3.0, lat, lon) == pytest.approx((n0, e0), abs=1e-6)
    n, e = latlon_to_ne(0.0, 179.99999, 0.0, -179.99999)  # across the date line: 2e-5 deg east, not 360
    assert e == pytest.approx(math.radians(2e-5) * EARTH_RADIUS_M, rel=1e-6)


def test_geo_origin_to_ne():
    assert GeoOrigin(40.0, -3.0, 600.0).to_ne(40.0001, -3.0) == pytest.approx((11.132, 0.0), abs=1e-3)


# --------------------------------------------------------------------------
# SITL clock


def test_sitl_clock_extrapolates_at_speedup_and_never_goes_back():
    mono = [100.0]
    clock = SitlClock(speedup=2.0, monotonic=lambda: mono[0])
    assert clock.now() is None
    clock.update(5000)
    mono[0] = 100.5
    assert clock.now() == pytest.approx(6.0)       # 5 s + 0.5 s wall * 2
    clock.update(5900)                              # a late message: its stamp is behind the estimate
    assert clock.now() == pytest.approx(6.0)       # held, not stepped back
    mono[0] = 100.6
    assert clock.now() == pytest.approx(6.1)
    clock.update(500)                               # the SITL restarted
    assert clock.now() == pytest.approx(0.5)


# --------------------------------------------------------------------------
# truth tracking


def _sim_state(lat, lon, alt, vn=0.0, ve=0.0, vd=0.0, yaw=0.0):
    return dict(lat=lat * 1e7, lon=lon * 1e7, lat_int=int(round(lat * 1e7)), lon_int=int(round(lon * 1e7)),
                alt=alt, vn=vn, ve=ve, vd=vd, roll=0.01, pitch=-0.02, yaw=yaw)


def test_tracker_vehicle_from_sim_state_and_ship_extrapolated():
    tr = TruthTracker()
    tr.handle("HEARTBEAT", dict(type=18, autopilot=8, base_mode=0), 1, 0.0, 191)  # a companion: not the vehicle
    assert tr.vehicle_system is None
    tr.handle("HEARTBEAT", dict(type=2, autopilot=3, base_mode=128), 1, 0.0, 1)
    tr.handle("HEARTBEAT", dict(type=11, autopilot=0, base_mode=0), 17, 0.0, 34)  # nor the ship
    tr.handle("HEARTBEAT", dict(type=18, autopilot=8, base_mode=0), 1, 0.5, 191)  # the companion again
    assert (tr.vehicle_system, tr.vehicle_component, tr.armed) == (1, 1, True)
    tr.handle("SIM_STATE", _sim_state(40.0, -3.0, 600.0), 1, 1.0)
    assert tr.origin == GeoOrigin(40.0, -3.0, 600.0)
    lat, lon = ne_to_latlon(40.0, -3.0, 3.0, 4.0)
    tr.handle("SIM_STATE", _sim_state(lat, lon, 602.5, vn=1.0, vd=-0.5, yaw=0.3), 1, 2.0)
    v = tr.vehicle_at(2.0)
    assert (v.north, v.east, v.height_m) == pytest.approx((3.0, 4.0, 2.5), abs=1e-2)
    assert (v.roll, v.pitch, v.yaw) == (0.01, -0.02, 0.3)
    assert tr.vehicle_at(2.5).north == pytest.approx(3.5, abs=1e-2)       # extrapolated with its velocity
    assert tr.vehicle_at(2.5).height_m == pytest.approx(2.75, abs=1e-2)
    # The ship: 5 Hz GLOBAL_POSITION_INT with its velocity, ATTITUDE yaw.
    tr.handle("ATTITUDE", dict(roll=0.0, pitch=0.0, yaw=0.5, yawspeed=0.04), 17, 2.0)
    slat, slon = ne_to_latlon(40.0, -3.0, -1.0, 2.0)
    tr.handle("GLOBAL_POSITION_INT", dict(lat=int(slat * 1e7), lon=int(slon * 1e7), alt=600000, relative_alt=0,
                                          vx=50, vy=-20, vz=0, hdg=2865), 17, 2.0)
    d = tr.deck_at(2.2)
    assert (d.north, d.east) == pytest.approx((-1.0 + 0.1, 2.0 - 0.04), abs=2e-2)
    assert d.yaw == pytest.approx(0.5 + 0.04 * 0.2)
    assert d.height_m == 0.0


def test_tracker_falls_back_to_global_position_int():
    tr = TruthTracker(vehicle_system=1)
    tr.handle("ATTITUDE", dict(roll=0.0, pitch=0.0, yaw=1.0, yawspeed=0.0), 1, 0.0)
    tr.handle("GLOBAL_POSITION_INT", dict(lat=400000000, lon=-30000000, alt=601000, relative_alt=1000,
                                          vx=0, vy=0, vz=0, hdg=0), 1, 0.0)
    v = tr.vehicle_at(0.0)
    assert (v.north, v.east, v.height_m, v.yaw) == pytest.approx((0.0, 0.0, 1.0, 1.0))
    assert tr.origin.alt_m == pytest.approx(600.0)


# --------------------------------------------------------------------------
# touchdown judge


def _fly_and_land(judge: TouchdownJudge, deck: DeckState, land_fwd: float, land_right: float,
                  ride: bool = True, dt: float = 0.1, v_error=(0.0, 0.0), slide_fwd_mps: float = 0.0) -> None:
    """Descend at 0.4 m/s onto the deck at (fwd, right) of its centre, get ON_GROUND 1 s later, disarm, ride;
    v_error is added to the velocity reported while on the deck, slide_fwd_mps slides it forward on the deck."""
    t, h = 0.0, 2.0
    c, s = math.cos(deck.yaw), math.sin(deck.yaw)
    armed, landed = True, 2
    t_contact = None
    while t < 20.0:
        d = deck.at(t)
        n = d.north + c * land_fwd - s * land_right
        e = d.east + s * land_fwd + c * land_right
        vd = 0.4 if h > 0.0 else 0.0
        h = max(h - vd * dt, 0.0)
        if h == 0.0 and t_contact is None:
            t_contact = t
        if t_contact is not None and t > t_contact + 1.0:
            landed = MAV_LANDED_STATE_ON_GROUND
        if t_contact is not None and t > t_contact + 1.2:
            armed = False
        if t_contact is not None:
            n, e = n + c * slide_fwd_mps * (t - t_contact), e + s * slide_fwd_mps * (t - t_contact)
        vn, ve = (d.vn, d.ve) if ride or t_contact is None else (0.0, 0.0)
        if t_contact is not None:
            vn, ve = vn + v_error[0], ve + v_error[1]
        if not ride and t_contact is not None:
            d0 = deck.at(t_contact)  # left behind where it touched down
            n, e = d0.north + c * land_fwd - s * land_right, d0.east + s * land_fwd + c * land_right
        judge.update(VehiclePose(t, n, e, -h, 0.0, 0.0, 0.0, vn, ve, vd if h > 0 else 0.0), d, armed, landed)
        t += dt


def test_judge_on_deck_and_rides_away():
    lines = []
    judge = TouchdownJudge(platform_size_m=1.0, on_touchdown=lambda td: lines.append(td.line()))
    deck = DeckState(0.0, 0.0, 0.0, 0.0, vn=0.5, ve=0.0)
    _fly_and_land(judge, deck, 0.2, -0.1)
    assert len(judge.touchdowns) == 1
    td = judge.touchdowns[0]
    assert td.on_deck and td.error_m == pytest.approx(math.hypot(0.2, 0.1), abs=1e-6)
    assert (td.error_fwd_m, td.error_right_m) == pytest.approx((0.2, -0.1))
    assert td.detected_by == "height" and td.vz_mps == pytest.approx(0.4)
    assert td.t_on_ground_s - td.t_contact_s == pytest.approx(1.3, abs=0.11)  # contact at 0.1 m: 0.25 s early
    assert td.t_disarm_s is not None and td.rode_away is True and td.outcome == "rode away"
    assert len(lines) == 1 and "ON deck" in lines[0] and "rode away" in lines[0]


def test_judge_rotated_deck_off_and_left_behind():
    # Deck turned 45 deg: 0.45 m forward and 0.45 m right of its centre (0.636 m away, 0.636 m north in the
    # world frame) is inside its square only when the square is rotated with the deck.
    deck = DeckState(0.0, 10.0, -5.0, math.pi / 4, vn=0.0, ve=0.5)
    judge = TouchdownJudge(platform_size_m=1.0)
    _fly_and_land(judge, deck, 0.45, 0.45)
    td = judge.touchdowns[0]
    assert td.on_deck  # inside in the deck's own frame
    judge2 = TouchdownJudge(platform_size_m=1.0)
    _fly_and_land(judge2, deck, 0.64, 0.0, ride=False)  # 0.64 m forward: off the square, stays on the ground
    td2 = judge2.touchdowns[0]
    assert not td2.on_deck and td2.error_m == pytest.approx(0.64, abs=1e-6)
    assert td2.rode_away is False and td2.outcome == "fell off"
    s = summary_line(judge.touchdowns + judge2.touchdowns)
    assert s.startswith("touchdowns: 2, on deck 1/2") and "rode away 1/2" in s


def test_judge_tells_riding_by_positions_not_by_a_misreported_velocity():
    # ArduCopter's SITL with its GPS off: SIM_STATE's velocity 0.19-0.21 m/s off the deck's while the drone rode it.
    deck = DeckState(0.0, 0.0, 0.0, 0.5, vn=0.4, ve=0.3)
    judge = TouchdownJudge(platform_size_m=1.0)
    _fly_and_land(judge, deck, 0.1, 0.0, v_error=(-0.13, -0.16))
    (td,) = judge.touchdowns
    assert td.rode_away is True and td.outcome == "rode away" and td.ride_drift_m == pytest.approx(0.0, abs=1e-9)
    # Sliding 0.1 m/s towards the deck's front: still on it after 5 s of riding, but not moving with it.
    judge = TouchdownJudge(platform_size_m=1.0)
    _fly_and_land(judge, deck, -0.3, 0.0, slide_fwd_mps=0.1)
    (td,) = judge.touchdowns
    assert td.on_deck and td.rode_away is False and td.outcome == "left behind"


def test_judge_ignores_start_on_deck_and_counts_on_ground():
    judge = TouchdownJudge()
    deck = DeckState(0.0, 0.0, 0.0, 0.0)
    judge.update(VehiclePose(0.0, 0.0, 0.0, 0.0, 0, 0, 0), deck, False, MAV_LANDED_STATE_ON_GROUND)
    assert judge.touchdowns == []                     # parked on the deck at start: no touchdown
    judge.update(VehiclePose(1.0, 0.0, 0.0, -1.0, 0, 0, 0), deck, True, 2)
    judge.update(VehiclePose(2.0, 0.3, 0.0, -0.2, 0, 0, 0, vd=0.6), deck, True, MAV_LANDED_STATE_ON_GROUND)
    assert [t.detected_by for t in judge.touchdowns] == ["on_ground"]
    judge.update(VehiclePose(3.0, 0.3, 0.0, -1.0, 0, 0, 0), deck, True, 2)   # took off again without disarming
    assert judge.touchdowns[0].outcome == "took off"
    assert summary_line([]) == "touchdowns: 0"


# --------------------------------------------------------------------------
# against a real ArduCopter SITL


class _Companion:
    """Stands in for the companion on 5760 (the SITL waits for it): heartbeats, streams, the ship's reports."""

    def __init__(self):
        from pymavlink import mavutil
        deadline = time.monotonic() + 20.0
        while True:
            try:
                self.conn = mavutil.mavlink_connection("tcp:127.0.0.1:5760", source_system=255, source_component=190)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.lock = threading.Lock()
        self.tb: tuple[int, float] | None = None   # (vehicle time_boot_ms, monotonic at receipt)
        self.ship: list[tuple[float, float, float]] = []  # (sitl s, lat, lon)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        last_hb = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now - last_hb > 1.0:
                self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
                self.conn.mav.command_long_send(1, 1, 511, 0, 33, 100000, 0, 0, 0, 0, 0)
                last_hb = now
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            d = msg.to_dict()
            with self.lock:
                if msg.get_srcSystem() == 1 and "time_boot_ms" in d:
                    if self.tb is None or d["time_boot_ms"] > self.tb[0]:
                        self.tb = (d["time_boot_ms"], time.monotonic())
                if msg.get_srcSystem() == 17 and msg.get_type() == "GLOBAL_POSITION_INT":
                    self.ship.append((d["time_boot_ms"] / 1000.0, d["lat"] / 1e7, d["lon"] / 1e7))

    def sitl_time_s(self, mono: float) -> float | None:
        with self.lock:
            return None if self.tb is None else self.tb[0] / 1000.0 + (mono - self.tb[1])

    def close(self):
        self.stop.set()
        self.thread.join(2.0)
        self.conn.close()


def test_attach_against_real_sitl(tmp_path, arducopter_sitl):
    binary, copter = arducopter_sitl
    from sitl_mock.wire.frame_stream import FrameClient
    shutil.copy(copter, tmp_path / "copter.parm")
    for name in ("rangefinder.parm", "ship.parm"):
        shutil.copy(REPO / "config" / "ardupilot" / name, tmp_path / name)
    sitl = subprocess.Popen([str(binary), "--model", "+", "--speedup", "1", "-I0", "-w", "--home", "40.0,-3.0,600,0",
                             "--defaults", "copter.parm,rangefinder.parm,ship.parm"], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    companion = attach = client = None
    try:
        companion = _Companion()
        attach = Attach(frame_port=0, printer=None).start()
        host, port = attach.frame_address
        deadline = time.monotonic() + 30.0
        while client is None:
            try:
                # The first frame waits for the SITL's first position and its EKF origin: 8-10 s after boot, more
                # on a loaded machine (a 10 s timeout here failed when this test ran after the SITL demo's).
                client = FrameClient(host, port, timeout=60.0)
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        offsets, decks, seqs = [], [], []
        first = client.read()
        t_end = time.monotonic() + 15.0                  # 15 s of frames from the first one
        while time.monotonic() < t_end:
            seq, t_frame, img = first if first is not None else client.read()
            first = None
            mono = time.monotonic()
            assert img.shape == (480, 640, 3)
            seqs.append(seq)
            t_sitl = companion.sitl_time_s(mono)
            if t_sitl is not None:
                offsets.append(t_sitl - t_frame)
            if seq % 30 == 0:
                deck = attach.deck_at(t_frame)
                if deck is not None:
                    decks.append((t_frame, deck.north, deck.east))
        assert len(seqs) > 15 * 20, f"only {len(seqs)} frames in 15 s"
        # Stamped on the SITL's time_boot_ms timeline: a frame is shown ~latency (0.03 s) after its capture.
        offsets.sort()
        median = offsets[len(offsets) // 2]
        assert -0.1 < median < 0.3, f"frame stamps are {median:.3f} s off the SITL's time_boot_ms"
        # The deck follows the ship (0.5 m/s on a 12 m circle) as the ship reports it on 5760.
        assert len(decks) > 10
        span_s = decks[-1][0] - decks[0][0]
        assert span_s > 4.0
        speed = math.dist(decks[0][1:], decks[-1][1:]) / span_s   # a chord of the circle: a little under 0.5
        assert 0.35 < speed < 0.55, f"deck moved at {speed:.2f} m/s, the ship drives 0.5 m/s"
        origin = attach.tracker.origin
        with companion.lock:
            ship = list(companion.ship)
        for t, n, e in decks[len(decks) // 2:]:
            st, slat, slon = min(ship, key=lambda s: abs(s[0] - t))
            sn, se = origin.to_ne(slat, slon)
            assert math.dist((n, e), (sn, se)) < 0.5 * abs(st - t) + 0.15, (t, n, e, st, sn, se)
    finally:
        if client is not None:
            client.close()
        if attach is not None:
            attach.stop()
        if companion is not None:
            companion.close()
        sitl.terminate()
        try:
            sitl.wait(10)
        except subprocess.TimeoutExpired:
            sitl.kill()
            sitl.wait()
