"""MAVLink on the wire, as ArduCopter SITL speaks it, over the `Autopilot` model.

The server owns its sockets: TCP listeners that take any number of clients
(pymavlink's tcpin takes one), UDP sockets that either send to a fixed address
(`udpout`, a ground station's port) or listen (`udpin`). Each client has its
own parser, so one client's garbage cannot corrupt another's stream, its own
sequence numbers and its own message rates, as ArduPilot keeps them per link.

Like ArduCopter it sends only HEARTBEAT until a client asks for more (with
SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM or REQUEST_MESSAGE). Rates are in
simulated time: `update()` sends what is due at `autopilot.t`, so a sped-up
world gets sim-time rates, and every time field carries the simulated clock.

Nothing a client sends can stop the server: undecodable bytes, unknown
messages and messages for other systems are counted in `counters` and
dropped; messages addressed to another component or system are passed on to
the other clients, so a ground station can reach the companion computer.

With a signing key (`sitl-mock --signing-key FILE`) it signs everything it
sends, with its channel's number as link id, and refuses what is unsigned,
wrongly signed or replayed, as ArduPilot does, with ArduPilot's exception: its
first channel (SERIAL0, the SITL's TCP port 5760, a USB port on a real board,
assumed secure) takes unsigned messages too (and, as ArduPilot's callback is
asked about every message that fails the check, wrongly signed ones), and
passes them on like any other. A signed setup therefore puts the
companion on a later channel (SERIAL1 or higher), where signing holds. Its
timestamp starts from the wall clock, as an autopilot with GPS time does, and
moves on with simulated time.
"""
from __future__ import annotations

import functools
import logging
import math
import selectors
import socket
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.signing import SIGNING_EPOCH_UNIX_S, UNITS_PER_S, signature_matches
from sitl_mock.sim.autopilot import (
    FORCE_MAGIC,
    Arm,
    AttitudeTarget,
    Autopilot,
    Disarm,
    Land,
    MavResult,
    Mode,
    PositionTarget,
    SetMode,
    Takeoff,
    IGNORE_POS,
    IGNORE_VEL,
    IGNORE_YAW,
    IGNORE_YAW_RATE,
)
from sitl_mock.sim.faults import LinkFaultModel
from sitl_mock.sim.sensors import ekf_status_flags, gps_fix
from sitl_mock.sim.vehicle import GRAVITY_MPS2
from sitl_mock.wire.faulty_link import FaultyLink

log = logging.getLogger(__name__)

SYSTEM_ID = 1
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
DEFAULT_ENDPOINTS = ("tcpin:127.0.0.1:5760", "tcpin:127.0.0.1:5762", "udpout:127.0.0.1:14550")

# ArduPilot forces arming with this param2; forced disarming uses FORCE_MAGIC (21196).
FORCE_ARM_MAGIC = 2989
# ArduCopter 4.7.0, official release: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE.
FLIGHT_SW_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
)
# Modes in which ArduCopter 4.7 runs its horizontal position controller, which
# is what sets MAV_MODE_FLAG_GUIDED_ENABLED in its heartbeat.
POSITION_CONTROLLED_MODES = (Mode.GUIDED, Mode.LOITER, Mode.RTL, Mode.LAND, Mode.BRAKE)

_OUTBUF_MAX_BYTES = 64 * 1024     # per TCP client; beyond this messages are dropped
_RECV_BYTES = 65536
_STATUSTEXT_LEN = 50
_M_PER_DEG_E7 = 0.011131884502145034   # ArduPilot's LOCATION_SCALING_FACTOR: metres per 1e-7 degree of latitude
_TIME_EPS_S = 1e-9

_ID = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in (
    "HEARTBEAT", "SYS_STATUS", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
    "DISTANCE_SENSOR", "SCALED_IMU", "RAW_IMU", "BATTERY_STATUS", "EXTENDED_SYS_STATE",
    "HOME_POSITION", "AUTOPILOT_VERSION", "EKF_STATUS_REPORT", "GPS_RAW_INT",
)}

# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM id -> message ids), ArduCopter's grouping of what we send.
STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: (_ID["SCALED_IMU"], _ID["RAW_IMU"]),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (_ID["SYS_STATUS"], _ID["EXTENDED_SYS_STATE"], _ID["GPS_RAW_INT"]),
    mavlink.MAV_DATA_STREAM_POSITION: (_ID["LOCAL_POSITION_NED"], _ID["GLOBAL_POSITION_INT"]),
    mavlink.MAV_DATA_STREAM_EXTRA1: (_ID["ATTITUDE"],),
    mavlink.MAV_DATA_STREAM_EXTRA3: (_ID["DISTANCE_SENSOR"], _ID["BATTERY_STATUS"], _ID["EKF_STATUS_REPORT"]),
}
HEARTBEAT_INTERVAL_S = 1.0


@dataclass(frozen=True)
class GeoOrigin:
    """Where local NED (0, 0, 0), the EKF origin, is on Earth. Default: ArduPilot SITL's CMAC field."""

    lat_deg: float = -35.363261
    lon_deg: float = 149.165230
    alt_m: float = 584.0          # AMSL

    def to_global(self, north_m: float, east_m: float, down_m: float) -> tuple[int, int, int]:
        """(lat 1e-7 deg, lon 1e-7 deg, alt mm AMSL) of a local NED point, flat-Earth as ArduPilot offsets locations."""
        lat_e7 = self.lat_deg * 1e7 + north_m / _M_PER_DEG_E7
        lon_e7 = self.lon_deg * 1e7 + east_m / (_M_PER_DEG_E7 * math.cos(math.radians(self.lat_deg)))
        return round(lat_e7), round(lon_e7), round((self.alt_m - down_m) * 1000.0)


@dataclass(frozen=True)
class Endpoint:
    """`tcpin:HOST:PORT` (listen for TCP clients), `udpin:HOST:PORT` (listen for UDP peers),
    `udpout:HOST:PORT` (send to a peer, e.g. a ground station, and take its replies)."""

    kind: str
    host: str
    port: int

    KINDS = ("tcpin", "udpin", "udpout")

    @classmethod
    def parse(cls, text: str) -> Endpoint:
        kind, _, rest = text.partition(":")
        host, _, port = rest.rpartition(":")
        if kind not in cls.KINDS or not host or not port.isdecimal() or int(port) > 65535:
            raise ValueError(f"bad MAVLink endpoint {text!r}: expected tcpin|udpin|udpout:HOST:PORT")
        return cls(kind, host, int(port))

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


@dataclass
class ServerCounters:
    """What the server did with its input and output, summed over clients."""

    clients_accepted: int = 0
    clients_dropped: int = 0
    messages_received: int = 0     # decoded messages of the dialect
    garbage_bytes: int = 0         # bytes outside any frame
    bad_crc: int = 0               # frames that failed the checksum
    bad_frames: int = 0            # other undecodable frames (length, flags, payload)
    unknown_messages: int = 0      # well-framed, but not an ardupilotmega message
    not_for_us: int = 0            # addressed to another system or component
    forwarded: int = 0             # copies passed on to other clients
    unhandled: int = 0             # for us, but nothing this autopilot acts on
    bad_values: int = 0            # commands or setpoints with unusable (e.g. NaN) values
    sends_dropped: int = 0         # outgoing messages dropped on a full or failing link
    unsigned_refused: int = 0      # signing on: unsigned messages on a channel other than the first
    bad_signatures: int = 0        # signing on: signed with another key, or altered
    replays_refused: int = 0       # signing on: a stream's timestamp that did not move on


class _BadValue(ValueError):
    """A command parameter that cannot be used; answered with MAV_RESULT_DENIED."""


def _as_int(value: float) -> int:
    if not math.isfinite(value):
        raise _BadValue(value)
    return int(value)


def _clamp(value: float, lo: int, hi: int) -> int:
    # struct.pack refuses out-of-range integers; a wild value must not stop the server.
    return int(min(max(value, lo), hi)) if math.isfinite(value) else 0


def _i16(value: float) -> int:
    return _clamp(value, -32768, 32767)


# -- links ---------------------------------------------------------------------
class _TcpLink:
    """A TCP client socket with a bounded output buffer, so messages are never sent in part."""

    def __init__(self, sock: socket.socket, name: str):
        self.sock = sock
        self.name = name
        self.alive = True
        self._out = bytearray()

    def write(self, data: bytes) -> bool:
        if len(self._out) + len(data) > _OUTBUF_MAX_BYTES:
            return False
        self._out += data
        self.flush()
        return True

    def flush(self) -> None:
        while self._out and self.alive:
            try:
                n = self.sock.send(self._out)
            except BlockingIOError:
                return
            except OSError:
                self.alive = False
                return
            del self._out[:n]

    def close(self) -> None:
        self.sock.close()


class _UdpLink:
    """One peer address on a shared UDP socket. A UDP peer cannot be seen to leave: it stays until close()."""

    def __init__(self, sock: socket.socket, address: tuple[str, int]):
        self.sock = sock
        self.address = address
        self.name = f"udp {address[0]}:{address[1]}"
        self.alive = True

    def write(self, data: bytes) -> bool:
        try:
            self.sock.sendto(data, self.address)
        except OSError:        # full buffer, or no route: the datagram is lost, as on a radio
            return False
        return True

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass                   # the socket belongs to the endpoint


# -- per-client message schedule --------------------------------------------------
@dataclass
class _Schedule:
    """Message intervals of one link in simulated time, with ArduPilot's semantics.

    REQUEST_DATA_STREAM sets the interval of every message in its group and
    remembers the group's rate; SET_MESSAGE_INTERVAL sets one message; the
    latest request wins. Interval 0 means "default": the rate of the message's
    group, 1 Hz for HEARTBEAT, otherwise off.
    """

    interval_s: dict[int, float] = field(default_factory=lambda: {_ID["HEARTBEAT"]: HEARTBEAT_INTERVAL_S})
    stream_hz: dict[int, float] = field(default_factory=dict)
    next_due: dict[int, float] = field(default_factory=dict)
    defaults_s: dict[int, float] = field(default_factory=dict)   # what streams unasked (PX4), and interval 0

    def set_stream(self, stream_id: int, rate_hz: float) -> None:
        groups = list(STREAM_GROUPS) if stream_id == mavlink.MAV_DATA_STREAM_ALL else [stream_id]
        for group in groups:
            self.stream_hz[group] = rate_hz
            for msg_id in STREAM_GROUPS.get(group, ()):
                self._set(msg_id, 1.0 / rate_hz if rate_hz > 0 else None)

    def set_interval(self, msg_id: int, interval_us: int) -> None:
        if interval_us == -1:
            self._set(msg_id, None)
        elif interval_us == 0:
            self._set(msg_id, self._default(msg_id))
        else:
            self._set(msg_id, max(interval_us, 1000) / 1e6)   # ArduPilot's floor: 1 ms

    def due(self, t: float) -> list[int]:
        return [m for m in self.interval_s if t + _TIME_EPS_S >= self.next_due.setdefault(m, t)]

    def sent(self, msg_id: int, t: float) -> None:
        interval = self.interval_s[msg_id]
        nxt = self.next_due[msg_id] + interval
        # After a stall keep the rate, not the backlog: no burst of catch-up messages.
        self.next_due[msg_id] = nxt if nxt > t else t + interval

    def _default(self, msg_id: int) -> float | None:
        if msg_id == _ID["HEARTBEAT"]:
            return HEARTBEAT_INTERVAL_S
        if msg_id in self.defaults_s:
            return self.defaults_s[msg_id]
        for group, members in STREAM_GROUPS.items():
            if msg_id in members and self.stream_hz.get(group, 0.0) > 0:
                return 1.0 / self.stream_hz[group]
        return None

    def _set(self, msg_id: int, interval_s: float | None) -> None:
        self.next_due.pop(msg_id, None)      # a new rate starts now
        if interval_s is None:
            self.interval_s.pop(msg_id, None)
        else:
            self.interval_s[msg_id] = interval_s


@dataclass
class _Client:
    link: _TcpLink | _UdpLink
    parser: mavlink.MAVLink
    channel: int = 0                                     # its endpoint's place in the list: 0 is SERIAL0
    schedule: _Schedule = field(default_factory=_Schedule)
    one_shots: list[int] = field(default_factory=list)   # REQUEST_MESSAGE ids to send on the next update
    seq: int = 0
    last_range_t: float | None = None                    # sample time of the last DISTANCE_SENSOR sent




@dataclass(frozen=True)
class _Command:
    """COMMAND_LONG and COMMAND_INT in one shape, as ArduPilot handles both (x, y unused here)."""

    command: int
    frame: int
    params: tuple[float, float, float, float]
    z: float


# -- the server ------------------------------------------------------------------------
class MavlinkServer:
    """MAVLink endpoints over an `Autopilot`: `poll()` reads and handles input, `update()` sends what is due."""

    def __init__(self, autopilot: Autopilot, endpoints: list[str] | tuple[str, ...] = DEFAULT_ENDPOINTS,
                 origin: GeoOrigin = GeoOrigin(), signing_key: bytes | None = None,
                 link_faults: LinkFaultModel | None = None):
        self.autopilot = autopilot
        self.link_faults = link_faults            # injected faults on every client's link (scenario `faults.link`)
        self.origin = origin
        self.counters = ServerCounters()
        self._mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.signing_key = signing_key
        self._streams: dict[tuple[int, int, int], int] = {}     # shared by all channels, as ArduPilot's
        self._verdict: str | None = None
        if signing_key is not None:
            self._sign_t0 = int((time.time() - SIGNING_EPOCH_UNIX_S) * UNITS_PER_S)
            self._mav.signing.secret_key = signing_key
            self._mav.signing.sign_outgoing = True
            self._mav.signing.timestamp = self._sign_t0
        self._selector = selectors.DefaultSelector()
        self._sockets: list[tuple[Endpoint, socket.socket]] = []
        self._clients: list[_Client] = []
        self._udp_peers: dict[tuple[int, tuple[str, int]], _Client] = {}
        self._builders = {
            _ID["HEARTBEAT"]: self._heartbeat,
            _ID["SYS_STATUS"]: self._sys_status,
            _ID["ATTITUDE"]: self._attitude,
            _ID["LOCAL_POSITION_NED"]: self._local_position,
            _ID["GLOBAL_POSITION_INT"]: self._global_position,
            _ID["DISTANCE_SENSOR"]: self._distance_sensor,
            _ID["SCALED_IMU"]: self._scaled_imu,
            _ID["RAW_IMU"]: self._raw_imu,
            _ID["BATTERY_STATUS"]: self._battery_status,
            _ID["EXTENDED_SYS_STATE"]: self._extended_sys_state,
            _ID["HOME_POSITION"]: self._home_position,
            _ID["AUTOPILOT_VERSION"]: self._autopilot_version,
            _ID["EKF_STATUS_REPORT"]: self._ekf_status_report,
            _ID["GPS_RAW_INT"]: self._gps_raw_int,
        }
        self._handlers = {
            "HEARTBEAT": lambda client, msg: None,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "SET_ATTITUDE_TARGET": self._on_attitude_target,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "TIMESYNC": self._on_timesync,
            "PARAM_REQUEST_READ": self._on_param_request_read,
        }
        self._commands = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: lambda client, cmd: self.autopilot.command(Land()),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda client, cmd: self.autopilot.command(SetMode(Mode.RTL)),
            mavlink.MAV_CMD_NAV_LOITER_UNLIM: lambda client, cmd: self.autopilot.command(SetMode(Mode.LOITER)),
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }
        parsed = [Endpoint.parse(e) for e in endpoints]
        try:
            for endpoint in parsed:
                self._open(endpoint)
        except OSError as exc:
            self.close()
            raise OSError(exc.errno, f"cannot open {endpoint}: {exc.strerror}") from None

    # -- sockets -----------------------------------------------------------------
    def _open(self, endpoint: Endpoint) -> None:
        if endpoint.kind == "tcpin":
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            # Restart at once on the same port while old connections linger in TIME_WAIT.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sockets.append((endpoint, sock))
            sock.bind((endpoint.host, endpoint.port))
            sock.listen(8)
            callback = functools.partial(self._accept, sock)
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sockets.append((endpoint, sock))
            if endpoint.kind == "udpin":
                sock.bind((endpoint.host, endpoint.port))
            else:
                sock.bind(("0.0.0.0", 0))
                self._udp_peer(sock, (socket.gethostbyname(endpoint.host), endpoint.port))
            callback = functools.partial(self._read_udp, sock)
        sock.setblocking(False)
        self._selector.register(sock, selectors.EVENT_READ, callback)

    @property
    def addresses(self) -> list[str]:
        """The endpoints as bound (real ports where 0 was asked for; a udpout's is its target)."""
        out = []
        for endpoint, sock in self._sockets:
            host, port = sock.getsockname()[:2] if endpoint.kind != "udpout" else (endpoint.host, endpoint.port)
            out.append(f"{endpoint.kind}:{host}:{port}")
        return out

    @property
    def tcp_ports(self) -> list[int]:
        """Bound ports of the tcpin endpoints, in the order given."""
        return [sock.getsockname()[1] for endpoint, sock in self._sockets if endpoint.kind == "tcpin"]

    @property
    def client_count(self) -> int:
        return len(self._clients)

    def close(self) -> None:
        for client in self._clients:
            client.link.close()
        self._clients.clear()
        self._udp_peers.clear()
        for _, sock in self._sockets:
            if sock.fileno() >= 0 and sock in self._selector.get_map():
                self._selector.unregister(sock)
            sock.close()
        self._sockets.clear()
        self._selector.close()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                sock, (host, port) = listener.accept()
            except BlockingIOError:
                return
            except OSError as exc:       # e.g. out of file descriptors: try again next poll
                log.warning("accept failed: %s", exc)
                return
            sock.setblocking(False)
            # Telemetry is many small messages; send each at once.
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = _Client(_TcpLink(sock, f"tcp {host}:{port}"), self._new_parser(self._channel(listener)),
                             self._channel(listener), self._new_schedule())
            self._add_client(client)
            self._selector.register(sock, selectors.EVENT_READ, functools.partial(self._read_tcp, client))

    def _channel(self, sock: socket.socket) -> int:
        return next(i for i, (_, s) in enumerate(self._sockets) if s is sock)

    def _new_parser(self, channel: int) -> mavlink.MAVLink:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True      # bad bytes come back as BAD_DATA instead of raising
        if self.signing_key is not None:
            parser.signing.secret_key = self.signing_key
            parser.signing.stream_timestamps = self._streams
            parser.check_signature = functools.partial(self._check_signature, parser)
            parser.signing.allow_unsigned_callback = functools.partial(self._allow_unverified, channel)
        return parser

    def _check_signature(self, parser: mavlink.MAVLink, msgbuf, source_system: int, source_component: int) -> bool:
        # The signature first (pymavlink records the stream's timestamp before it checks), then the timestamp.
        if not signature_matches(self.signing_key, msgbuf):
            self._verdict = "bad_signatures"
            return False
        parser.signing.timestamp = self._mav.signing.timestamp      # a new stream may be a minute behind ours
        if not mavlink.MAVLink.check_signature(parser, msgbuf, source_system, source_component):
            self._verdict = "replays_refused"
            return False
        self._mav.signing.timestamp = max(self._mav.signing.timestamp, parser.signing.timestamp)
        return True

    def _allow_unverified(self, channel: int, parser, msg_id: int) -> bool:
        kind, self._verdict = self._verdict or "unsigned_refused", None
        if channel == 0:
            return True                   # ArduPilot: SERIAL0 (USB) takes what is not verified, as unsigned
        setattr(self.counters, kind, getattr(self.counters, kind) + 1)
        return False

    def _udp_peer(self, sock: socket.socket, address: tuple[str, int]) -> _Client:
        key = (sock.fileno(), address)
        client = self._udp_peers.get(key)
        if client is None:
            client = self._udp_peers[key] = _Client(_UdpLink(sock, address), self._new_parser(self._channel(sock)),
                                                    self._channel(sock), self._new_schedule())
            self._add_client(client)
        return client

    def _new_schedule(self) -> _Schedule:
        """A new link's schedule: like ArduCopter, nothing but HEARTBEAT until asked."""
        return _Schedule()

    def inject_link_faults(self, model: LinkFaultModel) -> None:
        """From now on every client's link has these faults (those connected already included)."""
        self.link_faults = model
        for client in self._clients:
            if isinstance(client.link, FaultyLink):
                client.link.model = model
            else:
                client.link = FaultyLink(client.link, model, lambda: self.autopilot.t)

    def _add_client(self, client: _Client) -> None:
        if self.link_faults is not None:
            client.link = FaultyLink(client.link, self.link_faults, lambda: self.autopilot.t)
        self._clients.append(client)
        self.counters.clients_accepted += 1
        log.info("MAVLink client %s connected", client.link.name)

    def _read_tcp(self, client: _Client) -> None:
        try:
            data = client.link.sock.recv(_RECV_BYTES)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            client.link.alive = False
            return
        self._receive(client, data)

    def _read_udp(self, sock: socket.socket) -> None:
        while True:
            try:
                data, address = sock.recvfrom(_RECV_BYTES)
            except BlockingIOError:
                return
            except OSError:          # e.g. a port-unreachable error reported on the socket: read on next poll
                return
            self._receive(self._udp_peer(sock, address[:2]), data)

    def _drop_dead(self) -> None:
        for client in [c for c in self._clients if not c.link.alive]:
            self._clients.remove(client)
            self._selector.unregister(client.link.sock)
            client.link.close()
            self.counters.clients_dropped += 1
            log.info("MAVLink client %s disconnected", client.link.name)

    # -- input ---------------------------------------------------------------------
    def poll(self) -> None:
        """Accept clients, read and handle everything that has arrived; never blocks."""
        for key, _ in self._selector.select(timeout=0):
            key.data()
        self._drop_dead()

    def _receive(self, client: _Client, data: bytes) -> None:
        try:
            messages = client.parser.parse_buffer(data) or []
        except Exception as exc:       # pymavlink should not raise with robust_parsing; if it does, resync
            log.debug("parser error on %s: %s", client.link.name, exc)
            self.counters.bad_frames += 1
            client.parser = self._new_parser(client.channel)
            return
        for msg in messages:
            self._dispatch(client, msg)

    def _dispatch(self, client: _Client, msg: mavlink.MAVLink_message) -> None:
        c = self.counters
        if isinstance(msg, mavlink.MAVLink_bad_data):
            if msg.reason == "Invalid signature":
                return                    # counted by _allow_unverified
            if msg.reason == "Bad prefix":
                c.garbage_bytes += len(msg.data)
            elif "CRC" in msg.reason:
                c.bad_crc += 1
            else:
                c.bad_frames += 1
            return
        if isinstance(msg, mavlink.MAVLink_unknown):
            c.unknown_messages += 1
            return
        if self.link_faults is not None and self.link_faults.lose(self.autopilot.t):
            return                        # lost on the way in (counted by the fault model)
        c.messages_received += 1
        if not self._for_us(msg):
            c.not_for_us += 1
            self._forward(client, msg)
            return
        if self._broadcast(msg):
            # ArduPilot routes broadcasts on to its other links (a companion's
            # STATUSTEXT reaches the ground station) and handles them itself too.
            self._forward(client, msg)
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            c.unhandled += 1
            return
        handler(client, msg)

    @staticmethod
    def _broadcast(msg: mavlink.MAVLink_message) -> bool:
        return getattr(msg, "target_system", 0) == 0 and getattr(msg, "target_component", 0) == 0

    @staticmethod
    def _for_us(msg: mavlink.MAVLink_message) -> bool:
        # ArduPilot's routing rule: broadcast (0) or our id, for system and component alike.
        system = getattr(msg, "target_system", 0)
        component = getattr(msg, "target_component", 0)
        return system in (0, SYSTEM_ID) and component in (0, COMPONENT_ID)

    def _forward(self, source: _Client, msg: mavlink.MAVLink_message) -> None:
        data = bytes(msg.get_msgbuf())      # unchanged: the sender's ids and sequence number
        for client in self._clients:
            if client is not source:
                self._write(client, data)
                self.counters.forwarded += 1

    # -- message handlers ----------------------------------------------------------------
    def _on_command_long(self, client: _Client, msg) -> None:
        # ArduPilot runs a COMMAND_LONG as a COMMAND_INT; a takeoff's altitude is then relative to home.
        takeoff = msg.command == mavlink.MAV_CMD_NAV_TAKEOFF
        frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT if takeoff else mavlink.MAV_FRAME_GLOBAL
        params = (msg.param1, msg.param2, msg.param3, msg.param4)
        self._run_command(client, msg, _Command(msg.command, frame, params, msg.param7))

    def _on_command_int(self, client: _Client, msg) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4)
        self._run_command(client, msg, _Command(msg.command, msg.frame, params, msg.z))

    def _run_command(self, client: _Client, msg, cmd: _Command) -> None:
        handler = self._commands.get(cmd.command)
        if handler is None:
            result = MavResult.UNSUPPORTED
        else:
            try:
                result = handler(client, cmd)
            except _BadValue:
                self.counters.bad_values += 1
                result = MavResult.DENIED
        self._ack(client, msg, cmd.command, result)

    def _ack(self, client: _Client, msg, command: int, result: int) -> None:
        self._send(client, self._mav.command_ack_encode(
            command, int(result), target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent()))

    def _cmd_arm_disarm(self, client: _Client, cmd: _Command) -> MavResult:
        action, magic = cmd.params[0], cmd.params[1]
        if action == 1.0:
            return self.autopilot.command(Arm(force=magic == FORCE_ARM_MAGIC))
        if action == 0.0:
            return self.autopilot.command(Disarm(force=magic == FORCE_MAGIC))
        if not math.isfinite(action):
            raise _BadValue(action)
        return MavResult.UNSUPPORTED

    def _set_mode(self, base_mode: int, custom_mode: int) -> MavResult:
        # ArduPilot takes only custom modes; without the flag the request is invalid.
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MavResult.DENIED
        return self.autopilot.command(SetMode(custom_mode))

    def _cmd_set_mode(self, client: _Client, cmd: _Command) -> MavResult:
        return self._set_mode(_as_int(cmd.params[0]), _as_int(cmd.params[1]))

    def _cmd_takeoff(self, client: _Client, cmd: _Command) -> MavResult:
        if cmd.frame != mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT:
            return MavResult.DENIED
        if not math.isfinite(cmd.z):
            raise _BadValue(cmd.z)
        return self.autopilot.command(Takeoff(altitude_m=cmd.z))

    def _cmd_set_message_interval(self, client: _Client, cmd: _Command) -> MavResult:
        msg_id, interval_us = _as_int(cmd.params[0]), _as_int(cmd.params[1])
        if msg_id not in self._builders:
            return MavResult.DENIED
        client.schedule.set_interval(msg_id, interval_us)
        return MavResult.ACCEPTED

    def _cmd_request_message(self, client: _Client, cmd: _Command) -> MavResult:
        msg_id = _as_int(cmd.params[0])
        if msg_id not in self._builders:
            return MavResult.FAILED
        client.one_shots.append(msg_id)
        return MavResult.ACCEPTED

    def _cmd_request_capabilities(self, client: _Client, cmd: _Command) -> MavResult:
        if cmd.params[0] != 1.0:
            return MavResult.FAILED
        client.one_shots.append(_ID["AUTOPILOT_VERSION"])
        return MavResult.ACCEPTED

    def _on_set_mode(self, client: _Client, msg) -> None:
        # ArduPilot acks the SET_MODE message with a COMMAND_ACK for "command" 11, SET_MODE's message id.
        self._ack(client, msg, mavlink.MAVLINK_MSG_ID_SET_MODE, self._set_mode(msg.base_mode, msg.custom_mode))

    def _on_position_target(self, client: _Client, msg) -> None:
        target = PositionTarget(
            frame=msg.coordinate_frame, type_mask=msg.type_mask,
            position=(msg.x, msg.y, msg.z), velocity=(msg.vx, msg.vy, msg.vz),
            acceleration=(msg.afx, msg.afy, msg.afz), yaw=msg.yaw, yaw_rate=msg.yaw_rate,
        )
        if not _used_fields_finite(target):
            self.counters.bad_values += 1
            return
        self.autopilot.set_position_target(target)

    def _on_attitude_target(self, client: _Client, msg) -> None:
        """As handle_message_set_attitude_target: the thrust must be given, the body rates all or none; an ill-defined
        message restarts the angle control (None). Rate control (the attitude ignored) is not modelled: levelled."""
        if not all(math.isfinite(v) for v in (*msg.q, msg.thrust, msg.body_roll_rate, msg.body_pitch_rate,
                                               msg.body_yaw_rate)):
            self.counters.bad_values += 1
            return
        rates = msg.type_mask & _ATTITUDE_RATES_IGNORE
        unit = abs(math.fsum(q * q for q in msg.q) - 1.0) <= 2e-3
        if msg.type_mask & (mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
                            | mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE) or rates not in (0, _ATTITUDE_RATES_IGNORE) \
                or not unit:
            self.autopilot.set_attitude_target(None)
            return
        self.autopilot.set_attitude_target(AttitudeTarget(*_quaternion_to_euler(msg.q), msg.thrust))

    def _on_param_request_read(self, client: _Client, msg) -> None:
        """The parameters the model has (its config's `params`)."""
        params = self.autopilot.config.params()
        names = list(params)
        name = msg.param_id if msg.param_index < 0 else (names[msg.param_index] if msg.param_index < len(names)
                                                         else None)
        if name not in params:
            return                                     # ArduPilot and PX4 stay silent about one they do not have
        value, kind = self._param_on_wire(name, params[name])
        self._send(client, self._mav.param_value_encode(name.encode("ascii"), value, kind, len(names),
                                                        names.index(name)))

    def _param_on_wire(self, name: str, value: float) -> tuple[float, int]:
        """PARAM_VALUE's value and type: ArduPilot sends its parameters as REAL32."""
        return value, mavlink.MAV_PARAM_TYPE_REAL32

    def _on_request_data_stream(self, client: _Client, msg) -> None:
        if msg.start_stop not in (0, 1):
            return                        # ArduPilot ignores other values
        client.schedule.set_stream(msg.req_stream_id, float(msg.req_message_rate) if msg.start_stop else 0.0)

    def _on_timesync(self, client: _Client, msg) -> None:
        if msg.tc1 != 0:
            return                        # a reply to a request we never make
        self._send(client, self._mav.timesync_encode(int(self.autopilot.t * 1e9), msg.ts1))

    # -- output ----------------------------------------------------------------------
    def update(self) -> None:
        """Send everything due at the autopilot's simulated time, and its status texts."""
        t = self.autopilot.t
        texts = self.autopilot.statustexts
        while texts:
            severity, text = texts.pop(0)
            msg = self._mav.statustext_encode(severity, text.encode("ascii", "replace")[:_STATUSTEXT_LEN])
            for client in self._clients:
                self._send(client, msg)
        for client in self._clients:
            for msg_id in client.schedule.due(t):
                msg = self._builders[msg_id](client, fresh_only=True)
                if msg is not None:        # nothing to report yet: stays due until there is
                    self._send(client, msg)
                    client.schedule.sent(msg_id, t)
            while client.one_shots:
                msg = self._builders[client.one_shots.pop(0)](client, fresh_only=False)
                if msg is not None:
                    self._send(client, msg)
            client.link.flush()
        self._drop_dead()

    def _send(self, client: _Client, msg: mavlink.MAVLink_message) -> None:
        # One encoder, with each link's own sequence numbers, as ArduPilot numbers each channel.
        self._mav.seq = client.seq
        if self.signing_key is not None:
            signing = self._mav.signing
            signing.link_id = client.channel
            signing.timestamp = max(signing.timestamp, self._sign_t0 + int(self.autopilot.t * UNITS_PER_S))
        data = msg.pack(self._mav)
        client.seq = (client.seq + 1) % 256
        self._write(client, data)

    def _write(self, client: _Client, data: bytes) -> None:
        if not client.link.write(data):
            self.counters.sends_dropped += 1

    # -- message builders: autopilot state -> MAVLink ------------------------------------------
    @property
    def _time_boot_ms(self) -> int:
        return self.autopilot.time_boot_ms

    @property
    def _time_usec(self) -> int:
        return int(self.autopilot.t * 1e6)

    def _heartbeat(self, client: _Client, fresh_only: bool):
        ap = self.autopilot
        base_mode = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                     | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if ap.mode in POSITION_CONTROLLED_MODES:
            base_mode |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        # ArduCopter reports STANDBY while landed (armed or not), ACTIVE once flying.
        status = mavlink.MAV_STATE_STANDBY if ap.land_complete else mavlink.MAV_STATE_ACTIVE
        return self._mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                          base_mode, int(ap.mode), status)

    def _sys_status(self, client: _Client, fresh_only: bool):
        battery = self.autopilot.world.sensors.battery
        if battery is None:
            return None
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION
                   | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
                   | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        motors = mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        enabled = sensors | (motors if self.autopilot.armed else 0)
        c = self.counters
        return self._mav.sys_status_encode(
            sensors | motors, enabled, sensors | motors, 0,
            _clamp(battery.voltage_v * 1000.0, 0, 65535), _i16(battery.current_a * 100.0),
            int(battery.remaining_pct), 0, _clamp(c.bad_crc + c.bad_frames, 0, 65535), 0, 0, 0, 0)

    def _attitude(self, client: _Client, fresh_only: bool):
        a = self.autopilot.world.sensors.attitude
        if a is None:
            return None
        return self._mav.attitude_encode(self._time_boot_ms, a.roll, a.pitch, a.yaw,
                                         a.rollspeed, a.pitchspeed, a.yawspeed)

    def _local_position(self, client: _Client, fresh_only: bool):
        e = self.autopilot.world.sensors.ekf
        if e is None or not e.aiding:
            return None
        return self._mav.local_position_ned_encode(self._time_boot_ms, *e.p_local, *e.v_local)

    def _home_z(self) -> float:
        home = self.autopilot.home_local
        return float(home[2]) if home is not None else 0.0   # before arming: the EKF origin

    def _global_position(self, client: _Client, fresh_only: bool):
        s = self.autopilot.world.sensors
        if s.ekf is None or s.attitude is None:
            return None
        p, v = s.ekf.p_local, s.ekf.v_local
        lat, lon, alt = self.origin.to_global(*p)
        relative_alt_mm = round((self._home_z() - p[2]) * 1000.0)
        hdg_cdeg = round(math.degrees(s.attitude.yaw) * 100.0) % 36000
        return self._mav.global_position_int_encode(
            self._time_boot_ms, lat, lon, alt, relative_alt_mm,
            _i16(v[0] * 100.0), _i16(v[1] * 100.0), _i16(v[2] * 100.0), hdg_cdeg)

    def _gps_raw_int(self, client: _Client, fresh_only: bool):
        world = self.autopilot.world
        if world.sensors.ekf is None:
            return None
        lat, lon, alt = self.origin.to_global(*world.sensors.ekf.p_local)
        fix, satellites = gps_fix(world.faults, world.t)
        return self._mav.gps_raw_int_encode(int(self.autopilot.world.t * 1e6), fix, lat, lon, alt,
                                            65535, 65535, 65535, 65535, satellites)

    def _distance_sensor(self, client: _Client, fresh_only: bool):
        r = self.autopilot.world.sensors.range
        if r is None or (fresh_only and client.last_range_t is not None and r.t <= client.last_range_t):
            return None
        client.last_range_t = r.t
        cfg = self.autopilot.world.config.sensors
        # As ArduPilot's SITL sends it: signal_quality 0 ("unknown") always, and below min_distance the distance
        # itself (0 on the deck); the receiver tells "too close" from min_distance.
        quality = 0
        return self._mav.distance_sensor_encode(
            self._time_boot_ms, round(cfg.rangefinder_min_m * 100.0), round(cfg.rangefinder_max_m * 100.0),
            _clamp(round(r.distance_m * 100.0), 0, 65535), mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND, 0,
            mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0, signal_quality=quality)

    def _imu_fields(self) -> tuple[int, ...] | None:
        imu = self.autopilot.world.sensors.imu
        if imu is None:
            return None
        accel_mg = [_i16(a / GRAVITY_MPS2 * 1000.0) for a in imu.accel_body_mps2]
        gyro_mradps = [_i16(g * 1000.0) for g in imu.gyro_body_radps]
        return (*accel_mg, *gyro_mradps, 0, 0, 0)          # no magnetometer

    def _scaled_imu(self, client: _Client, fresh_only: bool):
        fields = self._imu_fields()
        return None if fields is None else self._mav.scaled_imu_encode(self._time_boot_ms, *fields)

    def _raw_imu(self, client: _Client, fresh_only: bool):
        # ArduPilot fills RAW_IMU with the same mG and mrad/s as SCALED_IMU.
        fields = self._imu_fields()
        return None if fields is None else self._mav.raw_imu_encode(self._time_usec, *fields)

    def _battery_status(self, client: _Client, fresh_only: bool):
        b = self.autopilot.world.sensors.battery
        if b is None:
            return None
        # No per-cell voltages: ArduPilot puts the total in the first cell, UINT16_MAX in the rest.
        voltages = [_clamp(b.voltage_v * 1000.0, 0, 65534)] + [65535] * 9
        return self._mav.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_UNKNOWN, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, voltages,
            _i16(b.current_a * 100.0), _clamp(b.consumed_mah, 0, 2**31 - 1), -1, int(b.remaining_pct))

    def _ekf_status_report(self, client: _Client, fresh_only: bool):
        ekf = self.autopilot.world.sensors.ekf
        if ekf is None:
            return None
        v = ekf.variance
        return self._mav.ekf_status_report_encode(ekf_status_flags(ekf), v, v, v, 0.02, 0.0)

    def _extended_sys_state(self, client: _Client, fresh_only: bool):
        return self._mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, int(self.autopilot.landed_state))

    def _home_position(self, client: _Client, fresh_only: bool):
        home = self.autopilot.home_local
        if home is None:
            return None
        lat, lon, alt = self.origin.to_global(*home)
        return self._mav.home_position_encode(lat, lon, alt, *map(float, home), [1.0, 0.0, 0.0, 0.0],
                                              0.0, 0.0, 0.0, time_usec=self._time_usec)

    def _autopilot_version(self, client: _Client, fresh_only: bool):
        return self._mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0,
                                                  [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)


_ATTITUDE_RATES_IGNORE = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                          | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                          | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)


def _quaternion_to_euler(q) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad, ZYX) of a unit quaternion (w, x, y, z), as SET_ATTITUDE_TARGET carries it."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def _used_fields_finite(target: PositionTarget) -> bool:
    """Are the fields the type mask says to use all finite numbers?"""
    m = target.type_mask
    used = []
    if m & IGNORE_POS != IGNORE_POS:
        used += target.position
    if m & IGNORE_VEL != IGNORE_VEL:
        used += target.velocity
    if not m & IGNORE_YAW:
        used.append(target.yaw)
    if not m & IGNORE_YAW_RATE:
        used.append(target.yaw_rate)
    return all(math.isfinite(v) for v in used)

