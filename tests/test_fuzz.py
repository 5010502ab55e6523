"""Fuzzing everything that reads outside input (issue 12): no input may crash or wedge, each bad one is counted.

Property-based, with hypothesis, derandomized (tests/conftest.py's profile): MAVLink messages with random
fields (NaN, inf, out-of-range enums), from the autopilot and from other systems, unknown messages and
corrupted streams, into the link's parser and handlers; the camera frame stream; config files; connection
strings; camera sources. The pure parsing paths are driven directly, without sockets.
"""
from __future__ import annotations

import asyncio
import logging
import math
import re
import time
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import frame_protocol
from companion.camera import CameraError, CameraReader, CameraSourceConfig, parse_camera_source
from companion.config import config_from_dict, load_config
from companion.config_loader import ConfigError
from companion.mavlink.connection import LinkError, parse_connection
from companion.mavlink.link import MavlinkLink
from companion.mavlink.signing import Signing
from companion.mavlink.telemetry import rangefinder_reading

AUTOPILOT = (1, 1)


# -- MAVLink ------------------------------------------------------------------------------------------
class _Sink:
    def write(self, data: bytes) -> int:
        return len(data)


def _offline_link(**kwargs) -> MavlinkLink:
    """A link whose transport is a parser and a sink: bytes go in through _receive, as the reader gives them."""
    link = MavlinkLink("udpout:127.0.0.1:9", **kwargs)
    mav = mavlink.MAVLink(_Sink(), srcSystem=1, srcComponent=191)
    mav.robust_parsing = True
    link._conn = SimpleNamespace(mav=mav, close=lambda: None,
                                 setup_signing=lambda key, **kw: _setup_signing(mav, key, **kw))
    if link.signing is not None:
        link._setup_signing()
    return link


def _setup_signing(mav, key, sign_outgoing, allow_unsigned_callback, initial_timestamp, link_id):
    mav.signing.secret_key, mav.signing.sign_outgoing = key, sign_outgoing
    mav.signing.allow_unsigned_callback, mav.signing.timestamp = allow_unsigned_callback, initial_timestamp
    mav.signing.link_id = link_id


_INT = re.compile(r"(u?)int(\d+)_t")
# What the link reads, and a few it does not.
_MESSAGES = [mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{name}")] for name in (
    "HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "DISTANCE_SENSOR", "EXTENDED_SYS_STATE", "SYS_STATUS",
    "BATTERY_STATUS", "HOME_POSITION", "EKF_STATUS_REPORT", "COMMAND_ACK", "TIMESYNC", "STATUSTEXT",
    "SYSTEM_TIME", "COMMAND_LONG", "COMMAND_INT", "GPS_RAW_INT", "PARAM_VALUE", "SET_POSITION_TARGET_LOCAL_NED")]


def _field(kind: str, length: int):
    if kind == "char":
        return st.binary(max_size=length)
    if kind in ("float", "double"):
        one = st.floats(width=32 if kind == "float" else 64, allow_nan=True, allow_infinity=True)
    else:
        unsigned, bits = _INT.match(kind).groups()
        bits = int(bits)
        one = st.integers(0, 2**bits - 1) if unsigned else st.integers(-(2**(bits - 1)), 2**(bits - 1) - 1)
    return st.lists(one, min_size=length, max_size=length) if length else one


@st.composite
def messages(draw):
    cls = draw(st.sampled_from(_MESSAGES))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    values = [draw(_field(kind, lengths[name])) for name, kind in zip(cls.fieldnames, cls.fieldtypes)]
    source = draw(st.one_of(st.just(AUTOPILOT), st.tuples(st.integers(0, 255), st.integers(0, 255))))
    return cls(*values), source


def _frame(msg, source: tuple[int, int]) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=source[0], srcComponent=source[1])
    return msg.pack(mav)


def _heartbeat(custom_mode: int) -> bytes:
    msg = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode,
                                            mavlink.MAV_STATE_STANDBY, 3)
    return _frame(msg, AUTOPILOT)


def _feed(link: MavlinkLink, data: bytes, cuts: list[int]) -> None:
    """data in pieces, as a socket delivers it."""
    edges = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    for a, b in zip(edges, edges[1:]):
        link._receive(data[a:b], time.monotonic())


def _run(body) -> None:
    async def inside_a_loop():            # handlers may spawn tasks (a home request on arming)
        link = body()
        link.close()
    asyncio.run(inside_a_loop())


_RESYNC = bytes(300)     # longer than any frame: whatever frame a corruption started, it ends in here


@given(st.lists(messages(), max_size=30), st.lists(st.integers(0, 10_000), max_size=8))
def test_any_well_framed_messages_are_all_read_and_the_link_still_follows_the_autopilot(batch, cuts):
    def body():
        link = _offline_link()
        link._receive(_heartbeat(4), 0.0)                                # the autopilot is known
        _feed(link, b"".join(_frame(m, s) for m, s in batch), cuts)
        link._receive(_heartbeat(9), 0.0)
        c = link.counters
        assert c.messages_received == len(batch) + 2                     # none lost, none raised
        assert link.target == AUTOPILOT and link.vehicle.custom_mode == 9
        for telemetry in (link.attitude, link.local_position, link.home):
            assert telemetry is None or all(map(math.isfinite, _numbers(telemetry)))
        return link
    _run(body)


def _numbers(reading) -> list[float]:
    out = []
    for value in vars(reading).values():
        if isinstance(value, float):
            out.append(value)
        elif isinstance(value, tuple):
            out += [v for v in value if isinstance(v, float)]
    return out


@given(st.lists(st.one_of(
    messages().map(lambda ms: _frame(*ms)),
    st.binary(max_size=300),                                           # garbage
    st.builds(lambda m, i, x: (lambda f: f[:i % len(f)] + bytes([x]) + f[i % len(f) + 1:])(_frame(*m)),
              messages(), st.integers(0, 300), st.integers(0, 255)),  # one byte changed
    messages().map(lambda ms: _frame(*ms)[:-3]),                       # cut short
    st.builds(lambda msgid, payload: bytes([0xFD, len(payload), 0, 0, 0, 9, 9, msgid & 0xFF, msgid >> 8 & 0xFF,
                                            msgid >> 16]) + payload + b"\0\0",
              st.integers(12_000, 2**24 - 1), st.binary(max_size=255)),  # unknown message ids
), max_size=25), st.lists(st.integers(0, 20_000), max_size=8))
def test_corrupted_streams_are_counted_and_the_link_resynchronizes(chunks, cuts):
    def body():
        link = _offline_link()
        link._receive(_heartbeat(4), 0.0)
        data = b"".join(chunks)
        _feed(link, data, cuts)
        link._receive(_RESYNC + _heartbeat(9), 0.0)
        c = link.counters
        assert link.vehicle.custom_mode == 9                              # not wedged
        assert c.garbage_bytes >= len(_RESYNC) - 280
        assert c.bad_frames + c.unknown_messages + c.messages_received + c.garbage_bytes > 0
        return link
    _run(body)


@given(st.lists(messages(), min_size=1, max_size=20))
def test_with_signing_on_no_unsigned_message_reaches_a_handler_or_becomes_a_signal(batch):
    def body():
        link = _offline_link(signing=Signing(bytes(range(1, 33)), link_id=1))
        link._receive(b"".join(_frame(m, s) for m, s in batch), 0.0)
        assert link.target is None and link.signals.empty()
        assert link.counters.messages_received == 0
        assert link.counters.unsigned_refused == len(batch)
        return link
    _run(body)


@given(st.integers(0, 2**32 - 1), st.integers(0, 65535), st.integers(0, 65535), st.integers(0, 65535))
def test_any_distance_sensor_fields_make_a_finite_reading(time_boot_ms, distance, lo, hi):
    reading = rangefinder_reading(time_boot_ms / 1000.0, distance, lo, hi)
    assert math.isfinite(reading.distance_m) and 0.0 <= reading.distance_m <= 655.35


def test_bad_input_is_logged_one_line_per_kind_not_one_per_message(caplog):
    def body():
        link = _offline_link()
        with caplog.at_level(logging.WARNING, logger="companion.mavlink.link"):
            for _ in range(50):
                link._receive(b"\x01\x02\x03" + _RESYNC[:5], 0.0)
                link._receive(bytes([0xFD, 1, 0, 0, 0, 9, 9, 0x60, 0xEA, 0, 0x42, 0, 0]), 0.0)
        assert link.counters.garbage_bytes == 400 and link.counters.unknown_messages == 50
        lines = [r.getMessage() for r in caplog.records]
        assert len(lines) == 2, lines
        assert any("bytes outside any MAVLink frame" in m for m in lines)
        assert any("a message not in the dialect" in m and "60000" in m for m in lines)
        return link
    _run(body)


# -- the camera frame stream -----------------------------------------------------------------------------
def _header(seq=0, t_us=0, width=4, height=3, channels=3, encoding=0, payload_len=None, header_len=30,
            magic=frame_protocol.MAGIC, version=frame_protocol.VERSION) -> bytes:
    payload_len = width * height * channels if payload_len is None else payload_len
    return frame_protocol._HEADER.pack(magic, version, header_len, seq, t_us, width, height, channels, encoding,
                                       payload_len) + bytes(max(header_len - 30, 0))


_FRAME_PIECES = st.one_of(
    st.builds(lambda w, h, c, seq, t: _header(seq, t, w, h, c) + bytes(w * h * c),
              st.integers(0, 8), st.integers(0, 8), st.sampled_from([1, 3, 4]), st.integers(0, 2**32 - 1),
              st.integers(0, 2**64 - 1)),                                         # well formed, or 0-sized
    st.builds(lambda p, n: _header(payload_len=p) + bytes(n), st.integers(0, 2**32 - 1), st.integers(0, 64)),
    st.builds(lambda e, hl: _header(encoding=e, header_len=hl) + bytes(36), st.integers(0, 255),
              st.integers(0, 65535)),
    st.builds(lambda m, v: _header(magic=m, version=v), st.binary(min_size=4, max_size=4), st.integers(0, 65535)),
    st.binary(max_size=64),
)


@given(st.lists(_FRAME_PIECES, max_size=8))
def test_the_frame_stream_reader_ends_on_any_bytes_with_a_camera_error_or_eof_never_a_crash(pieces):
    async def read() -> CameraReader:
        camera = CameraReader(CameraSourceConfig(source="sim:127.0.0.1:9"), clock=lambda: 0.0)
        reader = asyncio.StreamReader(limit=1 << 20)
        reader.feed_data(b"".join(pieces))
        reader.feed_eof()
        with pytest.raises((CameraError, asyncio.IncompleteReadError)):
            await asyncio.wait_for(camera._read_sim(reader), 5.0)              # ends: no wedge on EOF
        latest = camera.latest()
        assert latest is None or (latest.image.dtype == np.uint8 and latest.image.ndim == 3
                                  and latest.image.shape[2] == 3)
        return camera
    asyncio.run(read())


# -- configuration, connection strings, camera sources ----------------------------------------------------
_SECTIONS = {"service": {"link": ["connect", "component_id", "setpoint_rate_hz", "signing"],
                         "safety": ["hold_mode", "battery_low_pct", "operator_system_ids"],
                         "camera": ["source", "width", "fps"], "log": ["folder", "max_bytes_per_flight"]},
             "control": None, "detection": None, "tracking": None, "extends": None}
_VALUES = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8)),
                       lambda inner: st.one_of(st.lists(inner, max_size=3),
                                               st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                       max_leaves=6)


@st.composite
def configs(draw):
    data = {}
    for section in draw(st.lists(st.sampled_from(sorted(_SECTIONS)), max_size=3, unique=True)):
        subsections = _SECTIONS[section]
        if subsections is None:
            data[section] = draw(_VALUES)
            continue
        data[section] = {sub: {key: draw(_VALUES) for key in draw(st.lists(st.sampled_from(keys), max_size=3))}
                         for sub, keys in subsections.items() if draw(st.booleans())}
    return data


@given(configs())
def test_any_config_mapping_is_a_config_or_one_config_error(data):
    try:
        config_from_dict(data)
    except ConfigError as exc:
        assert "\n" not in str(exc).strip()       # one line: a key with a line break in it is quoted


@given(st.text(max_size=200))
def test_any_config_file_text_is_a_config_or_one_config_error(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("cfg") / "fuzz.yaml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        load_config(str(path))
    except ConfigError:
        pass


# Numbers as people and fuzzers write them: in range or not, signed, and in other scripts' digits
# ("²" passed str.isdigit() and then crashed int(): found by this test, fixed with isdecimal()).
_NUMBERS = st.one_of(st.integers(-5, 70_000).map(str),
                     st.text(st.characters(categories=["Nd", "No", "Nl", "Zs"]), min_size=1, max_size=5))


@given(st.one_of(st.text(max_size=40),
                 st.builds("{}:{}:{}".format, st.sampled_from(["tcp", "udp", "udpin", "udpout", "TCP"]),
                           st.text(max_size=10), _NUMBERS),
                 st.builds("{},{}".format, st.from_regex(r"/dev/[a-z]{1,6}\d?", fullmatch=True), _NUMBERS)))
def test_any_connection_string_is_a_spec_or_one_link_error(text):
    try:
        spec = parse_connection(text)
    except LinkError:
        return
    assert spec.kind in ("tcp", "udpin", "udpout", "serial")
    assert (spec.port is not None and 1 <= spec.port <= 65535) or (spec.baud is not None and spec.baud > 0)


@given(st.one_of(st.text(max_size=40), st.builds("sim:{}:{}".format, st.text(max_size=10), _NUMBERS), _NUMBERS,
                 st.from_regex(r"(rtsp|http|gst|file)://?.{0,10}", fullmatch=True)))
def test_any_camera_source_is_a_spec_or_one_camera_error(text):
    try:
        spec = parse_camera_source(text)
    except CameraError:
        return
    assert spec.kind and (spec.port is None or 1 <= spec.port <= 65535)

