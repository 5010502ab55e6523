"""MAVLink 2 signing: the key file, the timestamp state, and a signed companion against the signed mock.

The mock signs and checks as ArduPilot does, taking unsigned messages only on its first channel (SERIAL0);
the companion sits on SERIAL1, the ground station on SERIAL2 (tests/flight_rig.py). Outcomes are judged by
the mock's ground truth and the autopilot model, and by the counters of what each side refused.
"""
from __future__ import annotations

import asyncio
import os
import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.config import config_from_dict
from companion.config_loader import ConfigError
from companion.mavlink.connection import LinkError
from companion.mavlink.link import MavlinkLink
from companion.mavlink.signing import (MAX_TIMESTAMP, SigningError, SigningState, load_key, start_timestamp,
                                       unix_to_timestamp)
from companion.signal import SIGNALS
from sitl_mock.sim.autopilot import Mode
from tests.flight_rig import Rig
from tests.test_app import take_off


@pytest.fixture
def key_file(tmp_path) -> Path:
    path = tmp_path / "signing.key"
    path.write_bytes(os.urandom(32))
    path.chmod(0o600)
    return path


# -- the key file ---------------------------------------------------------------------------------
def test_a_key_file_holds_32_raw_bytes_or_64_hex_digits(tmp_path, key_file):
    raw = key_file.read_bytes()
    assert load_key(key_file) == raw
    hex_file = tmp_path / "hex.key"
    hex_file.write_text(raw.hex() + "\n")
    hex_file.chmod(0o640)                           # the service's group may read it
    assert load_key(hex_file) == raw


A_KEY = bytes(range(1, 33))                         # fixed, so that every test worker collects the same ids


@pytest.mark.parametrize("content, mode, message", [
    (None, 0o600, "no such file"),
    (A_KEY[:31], 0o600, "31 bytes; expected 32 raw bytes or 64 hex digits"),
    (b"z" * 64, 0o600, "expected 32 raw bytes"),
    (A_KEY, 0o644, "mode 644 lets other users read"),
    (A_KEY, 0o660, "mode 660 lets other users read or change it"),
    (bytes(32), 0o600, "all zeros"),
])
def test_a_key_file_that_cannot_be_used_is_one_clear_error(tmp_path, content, mode, message):
    path = tmp_path / "signing.key"
    if content is not None:
        path.write_bytes(content)
        path.chmod(mode)
    with pytest.raises(SigningError, match=message):
        load_key(path)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_a_key_file_this_user_cannot_read_is_one_clear_error(key_file):
    key_file.chmod(0o200)
    with pytest.raises(SigningError, match="cannot read it"):
        load_key(key_file)


def test_signing_in_the_config_names_files_never_the_key():
    config = config_from_dict({"service": {"link": {"signing": {"key_file": "/etc/companion/signing.key",
                                                                "state_file": "/var/lib/companion/signing.json"}}}})
    assert config.service.link.signing.link_id == 1
    assert config_from_dict({}).service.link.signing is None              # off unless configured
    with pytest.raises(ConfigError, match="state_file: required"):
        config_from_dict({"service": {"link": {"signing": {"key_file": "/etc/companion/signing.key"}}}})
    with pytest.raises(ConfigError, match="unknown key"):
        config_from_dict({"service": {"link": {"signing": {"key": "secret"}}}})


# -- the timestamp and its state ------------------------------------------------------------------
def test_the_state_survives_a_round_trip_and_a_damaged_one_is_an_error_not_a_fresh_start(tmp_path):
    path = tmp_path / "state.json"
    assert SigningState.read(path) is None                               # the first start
    SigningState(123_456, {(2, 255, 190): 99}, clean=True).write(path)
    assert SigningState.read(path) == SigningState(123_456, {(2, 255, 190): 99}, clean=True)
    path.write_text('{"timestamp": 5')
    with pytest.raises(SigningError, match="not valid JSON"):
        SigningState.read(path)
    path.write_text('{"timestamp": -1, "streams": []}')
    with pytest.raises(SigningError, match="expected"):
        SigningState.read(path)


def test_the_timestamp_restarts_past_all_it_can_have_sent_since_the_last_write():
    # It advances 100 000 units a second: a write every 10 s leaves at most 10 s (+ slack) unsaved.
    assert start_timestamp(SigningState(1_000), 10.0) >= 1_000 + 10 * 100_000
    assert start_timestamp(SigningState(MAX_TIMESTAMP), 10.0) == MAX_TIMESTAMP
    # Written as the link closed: nothing went out after it, so no margin (retries do not drift ahead).
    assert start_timestamp(SigningState(1_000, clean=True), 10.0) == 1_001
    assert unix_to_timestamp(1_420_070_400 + 1.5) == 150_000              # since 2015-01-01, in 10 µs
    assert unix_to_timestamp(0.0) == 0                                    # a Pi's 1970 clock: not below zero


# -- over the wire ---------------------------------------------------------------------------------
def signed_frame(key: bytes, name: str, timestamp: int, source=(255, 190), link_id: int = 2,
                 target_system: int = 1) -> bytes:
    """A COMMAND_LONG for the companion, signed as a ground station would sign it."""
    mav = mavlink.MAVLink(None, srcSystem=source[0], srcComponent=source[1])
    mav.signing.secret_key, mav.signing.link_id, mav.signing.timestamp = key, link_id, timestamp
    mav.signing.sign_outgoing = True
    return mav.command_long_encode(target_system, 191, SIGNALS[name], 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)


class RawClient:
    """A TCP client on one of the mock's ports: sends bytes as given, and collects COMMAND_ACKs."""

    def __init__(self, url: str):
        host, port = url.removeprefix("tcp:").rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)))
        self.sock.settimeout(0.05)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def acks(self, command: int, wall_s: float) -> list:
        found, deadline = [], time.monotonic() + wall_s
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_type() == "COMMAND_ACK" and msg.command == command:
                    found.append(msg)
        return found

    def close(self) -> None:
        self.sock.close()


def stranger_command(url: str, action) -> str:
    """action(link) from an unsigned client claiming the ground station's ids; 'no answer' if unanswered."""
    async def run():
        link = MavlinkLink(url, source_system=255, source_component=190, ack_timeout_s=0.4, command_attempts=2)
        try:
            await link.connect(5.0)
            return (await action(link)).result
        except LinkError:
            return "no answer"
        finally:
            link.close()
    return asyncio.run(run())


def stranger_signal(rig: Rig, name: str, url: str) -> str:
    try:
        return rig.signal(name, timeout_s=1.2, signed=False, url=url).result
    except LinkError:
        return "no answer"


def test_a_signed_companion_flies_the_signed_mock_onto_the_deck(key_file):
    rig = Rig(signing_key=key_file)
    try:
        take_off(rig)                                            # signed signals from SERIAL2
        rig.wait_for(lambda: rig.service.supervisor.pipeline.mission.m.ready_to_land, 10.0, "ready to land")
        assert rig.signal("land").result == "ACCEPTED"
        rig.wait_for(lambda: not rig.autopilot.armed, 30.0, "touchdown and disarm")
        assert rig.world.touchdowns[-1].on_deck and rig.world.contact == "deck"
        mock, ours = rig.runner.server.counters, rig.service.link.counters
        # The companion's port is SERIAL1, where the mock takes nothing unsigned: it was signed throughout.
        assert mock.unsigned_refused == 0 and mock.bad_signatures == 0
        assert (ours.unsigned_refused, ours.bad_signatures, ours.replays_refused) == (0, 0, 0)
    finally:
        rig.close()


def test_an_unsigned_stranger_cannot_take_off_land_or_change_the_mode(key_file):
    rig = Rig(signing_key=key_file)
    try:
        rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")
        rig.wait_for(lambda: rig.service.preflight() == [], 10.0, "preflight checks pass")
        # Through SERIAL0 the mock passes it on and the companion refuses it; on SERIAL2 the mock refuses it.
        for url in (rig.serial0_url, rig.gcs_url):
            assert stranger_signal(rig, "takeoff", url) == "no answer"
        assert stranger_command(rig.gcs_url, lambda link: link.arm()) == "no answer"
        t0 = rig.world.t
        rig.wait_for(lambda: rig.world.t > t0 + 2.0, 5.0, "2 s later")
        assert not rig.autopilot.armed and rig.service.supervisor.pipeline.state.value == "LANDED"

        take_off(rig)                                                          # the signed ground station
        for url in (rig.serial0_url, rig.gcs_url):
            assert stranger_signal(rig, "land", url) == "no answer"
        assert stranger_command(rig.gcs_url, lambda link: link.set_mode("LOITER")) == "no answer"
        assert stranger_command(rig.gcs_url, lambda link: link.land()) == "no answer"
        # Signed with another key, and far in the future: refused, and it must not lock the real stream out.
        forger = RawClient(rig.serial0_url)
        forger.send(signed_frame(os.urandom(32), "land", MAX_TIMESTAMP - 1))
        rig.wait_for(lambda: rig.service.link.counters.bad_signatures == 1, 3.0, "the forgery refused")
        forger.close()
        t0 = rig.world.t
        rig.wait_for(lambda: rig.world.t > t0 + 2.0, 5.0, "2 s later")
        assert rig.service.supervisor.pipeline.state.value == "TRACKING"
        assert rig.autopilot.mode == Mode.GUIDED and rig.autopilot.armed and rig.world.contact is None
        ours, mock = rig.service.link.counters, rig.runner.server.counters
        assert ours.unsigned_refused >= 2                    # the two commands that came through SERIAL0
        assert mock.unsigned_refused >= 5                    # the ones sent to SERIAL2, and their heartbeats
        assert rig.service.supervisor.refused_senders == 0   # none got as far as the sender filter
        assert rig.signal("land").result == "ACCEPTED"       # the ground station's stream still works
    finally:
        rig.close()


def test_a_replayed_signed_command_is_refused_also_right_after_the_companion_restarts(key_file):
    rig = Rig(signing_key=key_file)
    client = RawClient(rig.serial0_url)                      # SERIAL0 passes anything on: the companion judges
    try:
        rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")
        land = signed_frame(key_file.read_bytes(), "land", unix_to_timestamp(time.time()))
        client.send(land)
        answered = client.acks(mavlink.MAV_CMD_NAV_LAND, 1.0)
        assert [a.result for a in answered] == [mavlink.MAV_RESULT_TEMPORARILY_REJECTED]    # landed already
        client.send(land)                                                                     # the replay
        rig.wait_for(lambda: rig.service.link.counters.replays_refused == 1, 3.0, "the replay refused")
        assert client.acks(mavlink.MAV_CMD_NAV_LAND, 1.0) == []

        def restart() -> None:
            rig.stop_service()
            rig.start_service()
            rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")

        restart()                                            # its state, written on the way down, is read back
        client.send(land)
        rig.wait_for(lambda: rig.service.link.counters.replays_refused == 1, 3.0, "the replay refused again")
        assert client.acks(mavlink.MAV_CMD_NAV_LAND, 1.0) == []

        rig.stop_service()                                   # the control: without the state it would pass
        rig.signing_state.unlink()
        rig.start_service()
        rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")
        client.send(land)
        assert len(client.acks(mavlink.MAV_CMD_NAV_LAND, 2.0)) == 1
    finally:
        client.close()
        rig.close()
