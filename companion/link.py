"""The MAVLink link to the flight controller: the only module that imports pymavlink (DESIGN.md "Connections").

pymavlink's mavutil opens the transport (TCP client, UDP in or out, serial
port) and provides the MAVLink 2 encoder and parser; the rest is ours.

Reading is driven by asyncio, with no threads. Sockets, and serial ports on
POSIX, have a file descriptor, and the event loop's `add_reader` calls us as
soon as bytes arrive. Each wake drains the transport, so a message is handled
within one loop iteration and nothing polls. A transport without a descriptor
(pyserial on Windows), or a loop that cannot watch descriptors (Proactor),
falls back to a task that polls every `POLL_S`. The reader, the heartbeat,
the setpoint stream and the commands all run on the one event loop, so the
snapshots need no locks and commands are plain awaitables. Bytes are read with
the transport's `recv` and parsed with its `mav.parse_buffer`, not with
`recv_msg()`: that reads a message a few bytes at a time, keeps mavutil's own
per-message bookkeeping, and cannot tell the end of a TCP stream from a pause.

One timeline (DESIGN.md "Time"): every time here is in autopilot seconds, the
autopilot's time_boot_ms, learned by `Timeline` from message timestamps and
TIMESYNC replies. The rate is estimated too, so a simulator running N times
faster than real time is followed correctly. Anything the autopilot paces is on
this timeline: telemetry times, heartbeat age and gaps, our heartbeat, and the
setpoint stream. Waits for the link itself (opening it, the first heartbeat,
a COMMAND_ACK) are in wall-clock seconds, because they measure the link and
not the flight.

Bad input is counted in `LinkCounters` and dropped, never raised: garbage
bytes, frames that fail their checksum, unknown messages, non-finite values.
"""
from __future__ import annotations

import asyncio
import bisect
import dataclasses
import logging
import math
import os
import re
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

# mavutil picks its dialect, and so MAVLink 1 or 2, from this variable when it is imported.
os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from companion.mission import AutopilotRequest  # noqa: E402
from companion.pipeline import Telemetry  # noqa: E402

log = logging.getLogger(__name__)

DEFAULT_CONNECTION = "tcp:127.0.0.1:5760"
DEFAULT_SERIAL_BAUD = 57600
DEFAULT_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER       # 191

# ArduCopter custom_mode numbers.
ARDUCOPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17,
}
_MODE_NAMES = {number: name for name, number in ARDUCOPTER_MODES.items()}

# Message rates in Hz of autopilot time; 0 or less turns a message off.
DEFAULT_STREAM_RATES_HZ: dict[str, float] = {
    "ATTITUDE": 50.0, "LOCAL_POSITION_NED": 30.0, "DISTANCE_SENSOR": 10.0, "EXTENDED_SYS_STATE": 5.0,
    "SYS_STATUS": 1.0, "BATTERY_STATUS": 1.0, "HOME_POSITION": 0.5, "EKF_STATUS_REPORT": 2.0,
}
# EKF_STATUS_REPORT flags a local-position flight needs: attitude, horizontal velocity, relative
# horizontal and absolute vertical position.
EKF_NEEDED_FLAGS = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_REL
                    | mavlink.EKF_POS_VERT_ABS)

# Operator signals: commands a ground station addresses to our component.
OPERATOR_COMMANDS = {
    mavlink.MAV_CMD_NAV_TAKEOFF: "takeoff",
    mavlink.MAV_CMD_NAV_LAND: "land",
    mavlink.MAV_CMD_DO_GO_AROUND: "abort",
}

HEARTBEAT_PERIOD_S = 1.0
TIMESYNC_PERIOD_S = 1.0
TIMESYNC_LEARNING_PERIOD_S = 0.05   # wall clock, until the timeline has fitted its rate
POLL_S = 0.005                  # the fallback reader's period (wall clock)
MIN_STREAM_HZ = 10.0
DISARM_FORCE_MAGIC = 21196      # ArduPilot's param2 for a forced disarm
STATUSTEXT_LEN = 50             # one STATUSTEXT; longer texts are cut, not chunked
NAMED_VALUE_LEN = 10
_RECV_BYTES = 65536
_MAX_READS_PER_WAKE = 64        # keep the loop responsive if bytes never stop coming
_UINT16_UNKNOWN = 65535

# Velocity and yaw rate used; position, acceleration and yaw ignored.
VELOCITY_YAW_RATE_MASK = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)

# Heartbeats that carry an autopilot's id in their autopilot field but do not come from a vehicle.
_NOT_A_VEHICLE = frozenset({
    mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GIMBAL,
    mavlink.MAV_TYPE_ADSB, mavlink.MAV_TYPE_CAMERA, mavlink.MAV_TYPE_ANTENNA_TRACKER,
})
_AUTOPILOTS = frozenset({mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_AUTOPILOT_PX4})


class LinkError(Exception):
    """The MAVLink link failed, or was asked for something it cannot do."""


class CommandTimeout(LinkError):
    """A command got no COMMAND_ACK after all its attempts."""


# -- connection strings --------------------------------------------------------------
_FORMS = ("tcp:HOST:PORT, udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT (= udpin), "
          f"or a serial DEVICE[,BAUD] such as /dev/ttyACM0,921600 (baud {DEFAULT_SERIAL_BAUD} if omitted)")
_NETWORK_KINDS = {"tcp": "tcp", "udpin": "udpin", "udpout": "udpout", "udp": "udpin"}
_SERIAL_DEVICE = re.compile(r"(/\S+|COM\d+)", re.IGNORECASE)


@dataclass(frozen=True)
class ConnectionSpec:
    """Where the autopilot is: kind tcp, udpin, udpout (host, port) or serial (device, baud)."""

    kind: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def parse_connection(text: str = DEFAULT_CONNECTION) -> ConnectionSpec:
    """A --connect string as a ConnectionSpec; LinkError naming the accepted forms if it is not one."""
    def bad(reason: str) -> LinkError:
        return LinkError(f"bad connection {text!r} ({reason}): expected {_FORMS}")

    stripped = text.strip()
    prefix, colon, rest = stripped.partition(":")
    if colon and prefix.lower() in _NETWORK_KINDS:
        host, _, port = rest.rpartition(":")
        if not host or any(c.isspace() or c == ":" for c in host):
            raise bad("HOST must be a name or an IPv4 address")
        if not port.isdigit() or not 1 <= int(port) <= 65535:
            raise bad("port must be 1..65535")
        return ConnectionSpec(_NETWORK_KINDS[prefix.lower()], host=host, port=int(port))
    device, comma, baud = stripped.partition(",")
    if not _SERIAL_DEVICE.fullmatch(device):
        raise bad("unknown form")
    if comma and (not baud.isdigit() or int(baud) == 0):
        raise bad("baud must be a positive integer")
    return ConnectionSpec("serial", device=device, baud=int(baud) if comma else DEFAULT_SERIAL_BAUD)


def _open_transport(spec: ConnectionSpec, system: int, component: int):
    """The mavutil connection for spec. Blocking (a TCP connect): run it in a thread."""
    # Another importer may have loaded mavutil before MAVLINK20 was set; this re-selects MAVLink 2.
    mavutil.set_dialect("ardupilotmega")
    ids = dict(source_system=system, source_component=component)
    try:
        if spec.kind == "tcp":
            return mavutil.mavtcp(f"{spec.host}:{spec.port}", retries=0, **ids)
        if spec.kind in ("udpin", "udpout"):
            return mavutil.mavudp(f"{spec.host}:{spec.port}", input=spec.kind == "udpin", **ids)
        # The class itself, not mavlink_connection(): that opens an existing regular file as a log,
        # or runs it if it looks like a program, where we mean a serial port.
        return mavutil.mavserial(spec.device, baud=spec.baud, **ids)
    except ImportError:
        raise LinkError(f"cannot open {spec}: serial ports need pyserial, which is not installed") from None
    except OSError as exc:
        raise LinkError(f"cannot open {spec}: {exc.strerror or exc}") from None


# -- what the autopilot reports ------------------------------------------------------------
# Times are autopilot seconds. A message that carries time_boot_ms is stamped with it; one that does
# not is stamped with its arrival on the timeline, which is None until the timeline has a sample.
@dataclass(frozen=True)
class Attitude:
    t: float
    roll: float                                   # rad
    pitch: float
    yaw: float
    rates: tuple[float, float, float]             # body roll, pitch, yaw rates, rad/s


@dataclass(frozen=True)
class LocalPosition:
    t: float
    p_ned: tuple[float, float, float]             # m, local NED (the world frame)
    v_ned: tuple[float, float, float]             # m/s


@dataclass(frozen=True)
class Rangefinder:
    """The downward rangefinder. A reading below the sensor's minimum is kept as the minimum, and is in
    range: a drone resting on the deck reads its minimum, which means very low, not absent. A reading at
    or beyond the maximum is not in range: the ground is somewhere further away."""

    t: float
    distance_m: float
    in_range: bool


@dataclass(frozen=True)
class Vehicle:
    t: float | None
    armed: bool
    custom_mode: int
    mode_name: str
    landed_state: int                             # MAV_LANDED_STATE (EXTENDED_SYS_STATE); 0 undefined
    system_status: int                            # MAV_STATE


@dataclass(frozen=True)
class Home:
    t: float | None
    p_ned: tuple[float, float, float]             # m, local NED; ArduCopter sets it where it arms


@dataclass(frozen=True)
class Battery:
    t: float | None
    voltage_v: float | None
    remaining_pct: float | None


@dataclass(frozen=True)
class EkfStatus:
    t: float | None
    flags: int                                    # EKF_STATUS_FLAGS
    worst_variance: float                         # the largest of its variances; 1.0 is ArduPilot's failsafe level

    @property
    def healthy(self) -> bool:
        return (self.flags & EKF_NEEDED_FLAGS == EKF_NEEDED_FLAGS and not self.flags & mavlink.EKF_UNINITIALIZED
                and self.worst_variance < 1.0)


@dataclass(frozen=True)
class CommandResult:
    command: str                                  # MAV_CMD name without its prefix, e.g. NAV_TAKEOFF
    result: str                                   # MAV_RESULT name without its prefix, e.g. FAILED
    accepted: bool


@dataclass(frozen=True)
class OperatorSignal:
    name: str                                     # takeoff, land, abort
    source_system: int
    source_component: int
    command: int                                  # the MAV_CMD, for ack_command


@dataclass
class LinkCounters:
    """What came in on the link. Live counts; only the link changes them."""

    messages_received: int = 0      # decoded messages, from anyone
    garbage_bytes: int = 0          # bytes outside any frame
    bad_frames: int = 0             # failed checksum, or otherwise undecodable
    unknown_messages: int = 0       # well framed, but not in the dialect
    bad_values: int = 0             # telemetry with non-finite values, dropped
    ignored: int = 0                # from other systems, or not used (e.g. a forward-facing rangefinder)
    heartbeats_missed: int = 0      # expected 1 Hz autopilot heartbeats that did not come
    commands_unsupported: int = 0   # commands for us that we do not take, answered UNSUPPORTED
    autopilot_reboots: int = 0      # the autopilot's clock went back


# -- the autopilot's clock -------------------------------------------------------------------
class Timeline:
    """The autopilot's clock as a function of the local monotonic clock.

    Every timestamped message gives a sample (local time of arrival, autopilot time). The rate
    (autopilot seconds per local second: 1 for hardware, about N for a simulator at N x) is the
    least-squares slope over the last window_s. A message is stamped when it is sent and arrives late
    by the transport and the event loop, never early, so each sample is a lower bound on the autopilot
    time at its arrival. The estimate is the tightest bound among the samples of the last
    envelope_s: max(ap_i + rate * (now - mono_i)). The least-delayed message sets the offset, and a
    burst of delayed ones (a busy loop) does not drag it back, as a mean offset would.
    Time going back by more than reboot_backstep_s means the autopilot rebooted, so we start over.
    """

    def __init__(self, window_s: float = 2.0, envelope_s: float = 0.5, refit_s: float = 0.1,
                 min_fit_span_s: float = 0.2, reboot_backstep_s: float = 1.0):
        self.window_s = window_s
        self.envelope_s = envelope_s
        self.refit_s = refit_s
        self.min_fit_span_s = min_fit_span_s
        self.reboot_backstep_s = reboot_backstep_s
        self.rate = 1.0                 # until there is a span to fit; kept across a reboot
        self.fitted = False             # the rate has been fitted at least once
        self._samples: deque[tuple[float, float]] = deque(maxlen=8192)
        self._latest_ap_s = -math.inf
        self._fit_mono_s = -math.inf

    def add(self, mono_s: float, ap_s: float) -> bool:
        """Take a sample; True if it shows a reboot (the timeline restarted from it)."""
        rebooted = ap_s < self._latest_ap_s - self.reboot_backstep_s
        if rebooted:
            self._samples.clear()
            self._latest_ap_s = -math.inf
        self._samples.append((mono_s, ap_s))
        self._latest_ap_s = max(self._latest_ap_s, ap_s)
        while self._samples[0][0] < mono_s - self.window_s:
            self._samples.popleft()
        if mono_s - self._fit_mono_s >= self.refit_s:
            self._fit(mono_s)
        return rebooted

    def at(self, mono_s: float) -> float | None:
        """Autopilot time at local time mono_s; None before the first sample."""
        if not self._samples:
            return None
        newest = self._samples[-1][0]
        offset = -math.inf
        for m, ap in reversed(self._samples):
            if m < newest - self.envelope_s:
                break
            offset = max(offset, ap - self.rate * m)
        return offset + self.rate * mono_s

    def _fit(self, mono_s: float) -> None:
        self._fit_mono_s = mono_s
        if len(self._samples) < 3 or self._samples[-1][0] - self._samples[0][0] < self.min_fit_span_s:
            return
        samples = np.asarray(self._samples)
        dm, dap = samples[:, 0] - samples[:, 0].mean(), samples[:, 1] - samples[:, 1].mean()
        sxx, sxy = float(dm @ dm), float(dm @ dap)
        if sxx > 0 and sxy > 0:
            self.rate = sxy / sxx
            self.fitted = True


# -- short telemetry histories ----------------------------------------------------------------
S = TypeVar("S", Attitude, LocalPosition, Rangefinder)


class History(Generic[S]):
    """Snapshots of the last span_s of autopilot time, read at any time in that span.

    `at(t)` interpolates between the two snapshots around t (a camera frame falls between attitude
    samples) and gives the first or last snapshot for a t before or after them: no extrapolation.
    """

    def __init__(self, span_s: float, interpolate: Callable[[S, S, float], S]):
        self.span_s = span_s
        self._interpolate = interpolate
        self._items: deque[S] = deque()

    @property
    def latest(self) -> S | None:
        return self._items[-1] if self._items else None

    def __len__(self) -> int:
        return len(self._items)

    def add(self, item: S) -> None:
        if self._items and item.t <= self._items[-1].t:
            return                      # a repeat or a late arrival: what we have is as new
        self._items.append(item)
        while self._items[0].t < item.t - self.span_s:
            self._items.popleft()

    def at(self, t: float) -> S | None:
        if not self._items:
            return None
        i = bisect.bisect_left(self._items, t, key=lambda s: s.t)
        if i == 0:
            return self._items[0]
        if i == len(self._items):
            return self._items[-1]
        a, b = self._items[i - 1], self._items[i]
        return self._interpolate(a, b, (t - a.t) / (b.t - a.t))

    def clear(self) -> None:
        self._items.clear()


def nearest_reading(a: Rangefinder, b: Rangefinder, f: float) -> Rangefinder:
    """Range readings are not interpolated: between the deck and the ground a reading jumps by the deck's
    height, and a value in between would be neither."""
    return a if f < 0.5 else b


def _lerp(a: float, b: float, f: float) -> float:
    return a + (b - a) * f


def _lerp_angle(a: float, b: float, f: float) -> float:
    # The short way round: from 179 deg to -179 deg passes 180, not 0.
    return math.remainder(a + math.remainder(b - a, math.tau) * f, math.tau)


def _lerp3(a: tuple[float, ...], b: tuple[float, ...], f: float) -> tuple[float, float, float]:
    return tuple(_lerp(x, y, f) for x, y in zip(a, b))


def interpolate_attitude(a: Attitude, b: Attitude, f: float) -> Attitude:
    return Attitude(_lerp(a.t, b.t, f), _lerp_angle(a.roll, b.roll, f), _lerp_angle(a.pitch, b.pitch, f),
                    _lerp_angle(a.yaw, b.yaw, f), _lerp3(a.rates, b.rates, f))


def interpolate_position(a: LocalPosition, b: LocalPosition, f: float) -> LocalPosition:
    return LocalPosition(_lerp(a.t, b.t, f), _lerp3(a.p_ned, b.p_ned, f), _lerp3(a.v_ned, b.v_ned, f))


def rangefinder_reading(t: float, current_cm: int, min_cm: int, max_cm: int) -> Rangefinder:
    """A DISTANCE_SENSOR reading as the core needs it (see Rangefinder)."""
    # In range or not is decided from the distances alone, not from signal_quality: ArduPilot flags a
    # reading below the minimum as invalid, and for a drone on the deck that reading is the one we want.
    d_m, min_m, max_m = current_cm / 100.0, min_cm / 100.0, max_cm / 100.0
    return Rangefinder(t, min(max(d_m, min_m), max_m), d_m < max_m)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _enum_name(enum: str, value: int, prefix: str) -> str:
    entry = mavlink.enums[enum].get(value)
    return entry.name.removeprefix(prefix) if entry is not None else str(value)


def _battery_voltage_v(msg) -> float | None:
    """BATTERY_STATUS's total: the sum of its cells (the total sits in cell 0 when cells are unknown)."""
    cells_mv = [v for v in list(msg.voltages) + list(msg.voltages_ext or []) if v not in (0, _UINT16_UNKNOWN)]
    return sum(cells_mv) / 1000.0 if cells_mv else None


@dataclass(frozen=True)
class _Setpoint:
    values: tuple[float, float, float, float]      # forward, right, down (m/s), yaw rate (rad/s)
    t: float                                       # when the application gave it, autopilot time


# -- the link ----------------------------------------------------------------------------------
class MavlinkLink:
    """An asyncio MAVLink 2 link to one autopilot: telemetry snapshots, commands, setpoints, signals.

    source_system None takes the autopilot's system id, as a companion on the same vehicle should:
    a ground station then reaches us as (vehicle id, source_component).
    """

    def __init__(self, spec: ConnectionSpec | str = DEFAULT_CONNECTION, source_system: int | None = None,
                 source_component: int = DEFAULT_COMPONENT, history_s: float = 2.0,
                 ack_timeout_s: float = 1.0, command_attempts: int = 3):
        self.spec = spec if isinstance(spec, ConnectionSpec) else parse_connection(spec)
        self.system_id = source_system if source_system is not None else 1
        self._adopt_system_id = source_system is None
        self.component_id = source_component
        self.ack_timeout_s = ack_timeout_s
        self.command_attempts = command_attempts
        self.counters = LinkCounters()
        self.timeline = Timeline()
        self.signals: asyncio.Queue[OperatorSignal] = asyncio.Queue()
        self.target: tuple[int, int] | None = None         # the autopilot's (system, component)
        self.autopilot: int | None = None                  # MAV_AUTOPILOT of its heartbeat
        self.vehicle: Vehicle | None = None
        self._ranges: History[Rangefinder] = History(history_s, nearest_reading)
        self.home: Home | None = None
        self.battery: Battery | None = None
        self.ekf: EkfStatus | None = None                  # None: the autopilot does not report it
        self._attitudes: History[Attitude] = History(history_s, interpolate_attitude)
        self._positions: History[LocalPosition] = History(history_s, interpolate_position)
        self._conn = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed_reason: str | None = None
        self._reader_fd: int | None = None
        self._tasks: set[asyncio.Task] = set()
        self._stream_task: asyncio.Task | None = None
        self._setpoint: _Setpoint | None = None
        self._autopilot_seen: asyncio.Future | None = None
        self._pending: dict[int, asyncio.Future] = {}
        self._command_locks: dict[int, asyncio.Lock] = {}
        self._timesync_sent: deque[int] = deque(maxlen=8)
        self._heartbeat_mono: float | None = None
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            "ATTITUDE": self._on_attitude,
            "LOCAL_POSITION_NED": self._on_local_position,
            "DISTANCE_SENSOR": self._on_distance_sensor,
            "EXTENDED_SYS_STATE": self._on_extended_sys_state,
            "SYS_STATUS": self._on_sys_status,
            "BATTERY_STATUS": self._on_battery_status,
            "HOME_POSITION": self._on_home_position,
            "EKF_STATUS_REPORT": self._on_ekf_status_report,
            "COMMAND_ACK": self._on_command_ack,
            "TIMESYNC": self._on_timesync,
            "STATUSTEXT": self._on_statustext,
        }

    # -- lifecycle ------------------------------------------------------------------------------
    async def connect(self, timeout_s: float = 10.0) -> None:
        """Open the transport and wait for an autopilot's HEARTBEAT; LinkError if none within timeout_s."""
        if self._conn is not None or self._closed_reason is not None:
            raise LinkError(f"{self.spec}: a link connects once")
        self._loop = loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        try:
            self._conn = await asyncio.wait_for(
                asyncio.to_thread(_open_transport, self.spec, self.system_id, self.component_id), timeout_s)
        except asyncio.TimeoutError:
            raise LinkError(f"cannot open {self.spec} within {timeout_s:g} s") from None
        self._autopilot_seen = loop.create_future()
        self._start_reader(loop)
        # Heartbeats go out before the autopilot is heard: over udpout that is how it learns of us.
        self._spawn(self._heartbeat_loop())
        self._spawn(self._timesync_loop())
        try:
            await asyncio.wait_for(asyncio.shield(self._autopilot_seen), max(deadline - loop.time(), 0.0))
        except asyncio.TimeoutError:
            self.close()
            raise LinkError(f"no autopilot HEARTBEAT on {self.spec} within {timeout_s:g} s") from None
        except LinkError:
            self.close()
            raise

    def close(self) -> None:
        """Stop every task, fail any waiting command, release the transport. Safe to call twice."""
        if self._closed_reason is None:
            self._shut(f"link {self.spec} is closed")
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    @property
    def connected(self) -> bool:
        return self.target is not None and self._closed_reason is None

    def _shut(self, reason: str) -> None:
        self._closed_reason = reason
        if self._reader_fd is not None:
            self._loop.remove_reader(self._reader_fd)
            self._reader_fd = None
        for task in list(self._tasks):
            task.cancel()
        error = LinkError(reason)
        for future in [*self._pending.values(), self._autopilot_seen]:
            if future is not None and not future.done():
                future.set_exception(error)
                future.exception()        # retrieved: nobody may be waiting any more

    def _lose(self, reason: str) -> None:
        log.warning("MAVLink %s lost: %s", self.spec, reason)
        self._shut(f"link {self.spec} lost: {reason}")

    def _spawn(self, coro) -> asyncio.Task:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("MAVLink task failed", exc_info=task.exception())

    def _transport(self):
        """The open transport; LinkError if the link is closed, lost or not opened yet."""
        if self._closed_reason is not None:
            raise LinkError(self._closed_reason)
        if self._conn is None:
            raise LinkError(f"link {self.spec} is not connected: await connect() first")
        return self._conn

    def _to_autopilot(self):
        """The transport, for a message addressed to the autopilot: it must have been heard."""
        conn = self._transport()
        if self.target is None:
            raise LinkError(f"link {self.spec} has no autopilot yet: await connect() first")
        return conn

    # -- the clock ------------------------------------------------------------------------------
    def autopilot_time(self) -> float:
        """Now on the autopilot's timeline, in seconds since its boot."""
        t = self.timeline.at(time.monotonic())
        if t is None:
            raise LinkError(f"autopilot time on {self.spec} is not known yet: no timestamped message so far")
        return t

    def _now(self) -> float | None:
        return self.timeline.at(time.monotonic())

    def _time_boot_ms(self) -> int:
        t = self._now()
        return 0 if t is None else int(max(t, 0.0) * 1000.0) & 0xFFFFFFFF

    async def _every(self, period_s: float):
        """Tick every period_s of autopilot time. Kept on a schedule, because a plain sleep in a loop
        runs slow by the loop's overhead; after a stall the schedule restarts, with no burst of ticks."""
        due = time.monotonic()
        while True:
            due += period_s / self.timeline.rate
            delay = due - time.monotonic()
            if delay < 0:
                due, delay = due - delay, 0.0
            await asyncio.sleep(delay)
            yield

    def heartbeat_age_s(self) -> float:
        """Autopilot seconds since its last heartbeat; inf before the first."""
        if self._heartbeat_mono is None:
            return math.inf
        return (time.monotonic() - self._heartbeat_mono) * self.timeline.rate

    @property
    def last_heartbeat_t(self) -> float | None:
        return None if self._heartbeat_mono is None else self.timeline.at(self._heartbeat_mono)

    # -- telemetry --------------------------------------------------------------------------------
    @property
    def attitude(self) -> Attitude | None:
        return self._attitudes.latest

    @property
    def local_position(self) -> LocalPosition | None:
        return self._positions.latest

    @property
    def rangefinder(self) -> Rangefinder | None:
        return self._ranges.latest

    def telemetry_at(self, t: float) -> Telemetry:
        """Telemetry for the core at time t (a frame's capture time): attitude and position at t, from
        the history; the rangefinder reading nearest t, its age the time between that reading and t (a
        late frame keeps the reading of its own moment); state as now."""
        att, pos = self._attitudes.at(t), self._positions.at(t)
        rf, veh, home = self._ranges.at(t), self.vehicle, self.home
        p_local = pos.p_ned if pos is not None else None
        return Telemetry(
            roll=att.roll if att else 0.0, pitch=att.pitch if att else 0.0, yaw=att.yaw if att else 0.0,
            p_local=p_local, v_local=pos.v_ned if pos is not None else None,
            range_m=rf.distance_m if rf is not None and rf.in_range else None,
            # Either side of t: a reading just after the frame describes it as well as one just before.
            range_age_s=abs(t - rf.t) if rf is not None else math.inf,
            alt_above_home_m=home.p_ned[2] - p_local[2] if home is not None and p_local is not None else None,
            armed=veh.armed if veh else False, mode=veh.custom_mode if veh else 0,
            landed_state=veh.landed_state if veh else 0,
        )

    # -- reading ------------------------------------------------------------------------------------
    def _start_reader(self, loop: asyncio.AbstractEventLoop) -> None:
        fd = self._conn.fd
        if fd is not None:
            try:
                loop.add_reader(fd, self._drain, True)
                self._reader_fd = fd
                return
            except NotImplementedError:
                pass                      # a loop that cannot watch descriptors: poll instead
        self._spawn(self._poll_reader())

    async def _poll_reader(self) -> None:
        while True:
            self._drain(False)
            await asyncio.sleep(POLL_S)

    def _drain(self, readable: bool) -> None:
        """Read and handle all that has arrived. When the loop said the descriptor was readable, an
        empty first read of a TCP stream is its end: mavtcp returns b"" for both "no data" and EOF
        (and prints a line of its own on EOF)."""
        for i in range(_MAX_READS_PER_WAKE):
            try:
                data = self._conn.recv(_RECV_BYTES)
            except OSError as exc:
                self._lose(f"read failed: {exc}")
                return
            if not data:
                if readable and i == 0 and self.spec.kind == "tcp":
                    self._lose("the other end closed the connection")
                return
            self._receive(data, time.monotonic())

    def _receive(self, data: bytes, mono: float) -> None:
        try:
            messages = self._conn.mav.parse_buffer(data) or []
        except Exception as exc:         # robust parsing should return BAD_DATA instead; count it if not
            log.debug("MAVLink parser error on %s: %s", self.spec, exc)
            self.counters.bad_frames += 1
            return
        for msg in messages:
            self._dispatch(msg, mono)

    def _dispatch(self, msg, mono: float) -> None:
        c = self.counters
        if isinstance(msg, mavlink.MAVLink_bad_data):
            if msg.reason == "Bad prefix":
                c.garbage_bytes += len(msg.data)
            else:
                c.bad_frames += 1
            return
        if isinstance(msg, mavlink.MAVLink_unknown):
            c.unknown_messages += 1
            return
        c.messages_received += 1
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(msg)       # from anyone: a ground station reaches us through the autopilot
            return
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.target is None and kind == "HEARTBEAT" and self._is_autopilot(msg):
            self._adopt_autopilot(msg, source)
        if source != self.target:
            c.ignored += 1
            return
        time_boot_ms = getattr(msg, "time_boot_ms", None)
        if time_boot_ms is not None:
            self._clock_sample(mono, time_boot_ms / 1000.0)
        handler = self._handlers.get(kind)
        if handler is not None:
            handler(msg, mono)

    @staticmethod
    def _is_autopilot(msg) -> bool:
        return msg.autopilot in _AUTOPILOTS and msg.type not in _NOT_A_VEHICLE

    def _adopt_autopilot(self, msg, source: tuple[int, int]) -> None:
        self.target, self.autopilot = source, msg.autopilot
        if self._adopt_system_id:
            self.system_id = self._conn.mav.srcSystem = source[0]
        log.info("MAVLink %s: autopilot %d/%d", self.spec, *source)
        if self._autopilot_seen is not None and not self._autopilot_seen.done():
            self._autopilot_seen.set_result(source)

    def _clock_sample(self, mono: float, ap_s: float) -> None:
        if self.timeline.add(mono, ap_s):
            # Everything stamped on the old timeline is now meaningless, and home is set anew.
            self.counters.autopilot_reboots += 1
            self._attitudes.clear()
            self._positions.clear()
            self._ranges.clear()
            self.home = None
            log.warning("MAVLink %s: the autopilot's clock went back to %.3f s: it rebooted", self.spec, ap_s)

    # -- message handlers ------------------------------------------------------------------------
    def _on_heartbeat(self, msg, mono: float) -> None:
        rate = self.timeline.rate
        if self._heartbeat_mono is not None:
            gap_s = (mono - self._heartbeat_mono) * rate
            self.counters.heartbeats_missed += max(round(gap_s / HEARTBEAT_PERIOD_S) - 1, 0)
        self._heartbeat_mono = mono
        was_armed = self.vehicle is not None and self.vehicle.armed
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.vehicle = Vehicle(
            self.timeline.at(mono), armed, msg.custom_mode,
            _MODE_NAMES.get(msg.custom_mode, f"MODE_{msg.custom_mode}"),
            self.vehicle.landed_state if self.vehicle is not None else 0, msg.system_status)
        if armed and not was_armed:
            self._spawn(self._request_home())

    def _on_attitude(self, msg, mono: float) -> None:
        values = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if not _finite(*values):
            self.counters.bad_values += 1
            return
        self._attitudes.add(Attitude(msg.time_boot_ms / 1000.0, *values[:3], values[3:]))

    def _on_local_position(self, msg, mono: float) -> None:
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        if not _finite(*values):
            self.counters.bad_values += 1
            return
        self._positions.add(LocalPosition(msg.time_boot_ms / 1000.0, values[:3], values[3:]))

    def _on_distance_sensor(self, msg, mono: float) -> None:
        if msg.orientation != mavlink.MAV_SENSOR_ROTATION_PITCH_270:
            self.counters.ignored += 1    # not looking down: not a height
            return
        self._ranges.add(rangefinder_reading(msg.time_boot_ms / 1000.0, msg.current_distance,
                                             msg.min_distance, msg.max_distance))

    def _on_extended_sys_state(self, msg, mono: float) -> None:
        if self.vehicle is not None:
            self.vehicle = dataclasses.replace(self.vehicle, t=self.timeline.at(mono), landed_state=msg.landed_state)

    def _on_sys_status(self, msg, mono: float) -> None:
        voltage_v = msg.voltage_battery / 1000.0 if msg.voltage_battery != _UINT16_UNKNOWN else None
        self._set_battery(mono, voltage_v, msg.battery_remaining)

    def _on_battery_status(self, msg, mono: float) -> None:
        if msg.id == 0:                   # the primary battery, the one SYS_STATUS reports
            self._set_battery(mono, _battery_voltage_v(msg), msg.battery_remaining)

    def _set_battery(self, mono: float, voltage_v: float | None, remaining: int) -> None:
        self.battery = Battery(self.timeline.at(mono), voltage_v, float(remaining) if remaining >= 0 else None)

    def _on_ekf_status_report(self, msg, mono: float) -> None:
        variances = (msg.velocity_variance, msg.pos_horiz_variance, msg.pos_vert_variance, msg.compass_variance)
        if not _finite(*variances):
            self.counters.bad_values += 1
            return
        self.ekf = EkfStatus(self.timeline.at(mono), msg.flags, max(variances))

    def _on_home_position(self, msg, mono: float) -> None:
        if not _finite(msg.x, msg.y, msg.z):
            self.counters.bad_values += 1
            return
        self.home = Home(self.timeline.at(mono), (msg.x, msg.y, msg.z))

    def _on_command_ack(self, msg, mono: float) -> None:
        if getattr(msg, "target_system", 0) not in (0, self.system_id) or \
                getattr(msg, "target_component", 0) not in (0, self.component_id):
            return                        # another client's answer, passed on to us
        future = self._pending.get(msg.command)
        # IN_PROGRESS is not an answer yet; the final ack follows.
        if future is not None and not future.done() and msg.result != mavlink.MAV_RESULT_IN_PROGRESS:
            future.set_result(msg.result)

    def _on_timesync(self, msg, mono: float) -> None:
        if msg.tc1 != 0 and msg.ts1 in self._timesync_sent:
            self._timesync_sent.remove(msg.ts1)
            self._clock_sample(mono, msg.tc1 / 1e9)

    def _on_statustext(self, msg, mono: float) -> None:
        log.info("autopilot says (severity %d): %s", msg.severity, msg.text)

    def _on_command(self, msg) -> None:
        if msg.target_component != self.component_id or msg.target_system not in (0, self.system_id):
            self.counters.ignored += 1
            return
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        name = OPERATOR_COMMANDS.get(msg.command)
        if name is None:
            # MAVLink's command protocol: every command for a component gets an answer.
            self.counters.commands_unsupported += 1
            self.ack_command(msg.command, "UNSUPPORTED", source)
            return
        self.signals.put_nowait(OperatorSignal(name, *source, msg.command))

    # -- writing ----------------------------------------------------------------------------------
    async def _heartbeat_loop(self) -> None:
        self._send_heartbeat()
        async for _ in self._every(HEARTBEAT_PERIOD_S):
            self._send_heartbeat()

    def _send_heartbeat(self) -> None:
        self._conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                      0, 0, mavlink.MAV_STATE_ACTIVE)

    async def _timesync_loop(self) -> None:
        # Quick while the rate is unknown, so the timeline is right before any stream is on.
        while not self.timeline.fitted:
            self._send_timesync()
            await asyncio.sleep(TIMESYNC_LEARNING_PERIOD_S)
        async for _ in self._every(TIMESYNC_PERIOD_S):
            self._send_timesync()

    def _send_timesync(self) -> None:
        ts1 = time.monotonic_ns()
        self._timesync_sent.append(ts1)
        self._conn.mav.timesync_send(0, ts1)

    def ack_command(self, command: int, result: str, target: tuple[int, int]) -> None:
        """Answer a command sent to us (an OperatorSignal's) with a MAV_RESULT name such as ACCEPTED."""
        code = getattr(mavlink, f"MAV_RESULT_{result}", None)
        if code is None:
            raise LinkError(f"ack_command: unknown result {result!r}")
        self._transport().mav.command_ack_send(command, code, 0, 0, *target)

    def send_statustext(self, severity: str, text: str) -> None:
        """A STATUSTEXT for the ground station; severity a MAV_SEVERITY name such as INFO or WARNING."""
        code = getattr(mavlink, f"MAV_SEVERITY_{severity}", None)
        if code is None:
            raise LinkError(f"send_statustext: unknown severity {severity!r}")
        self._transport().mav.statustext_send(code, text.encode("ascii", "replace")[:STATUSTEXT_LEN])

    def send_named_float(self, name: str, value: float) -> None:
        """A NAMED_VALUE_FLOAT for the ground station's graphs (name at most 10 characters)."""
        if len(name) > NAMED_VALUE_LEN:
            raise LinkError(f"send_named_float: name {name!r} is longer than {NAMED_VALUE_LEN} characters")
        self._transport().mav.named_value_float_send(self._time_boot_ms(), name.encode("ascii", "replace"), value)

    # -- setpoints -----------------------------------------------------------------------------------
    def send_velocity_level(self, v_fwd: float, v_right: float, v_down: float, yaw_rate: float = 0.0) -> None:
        """A velocity setpoint in the level frame (m/s; yaw rate rad/s), which is ArduCopter's BODY_NED.
        Fire and forget: the autopilot does not ack setpoints."""
        values = (v_fwd, v_right, v_down, yaw_rate)
        if not _finite(*values):
            raise LinkError(f"send_velocity_level: non-finite setpoint {values}")
        now = self._now()
        self._setpoint = _Setpoint(values, now if now is not None else 0.0)
        self._send_setpoint(values)

    def _send_setpoint(self, values: tuple[float, float, float, float]) -> None:
        v_fwd, v_right, v_down, yaw_rate = values
        self._to_autopilot().mav.set_position_target_local_ned_send(
            self._time_boot_ms(), *self.target, mavlink.MAV_FRAME_BODY_NED, VELOCITY_YAW_RATE_MASK,
            0.0, 0.0, 0.0, v_fwd, v_right, v_down, 0.0, 0.0, 0.0, 0.0, yaw_rate)

    def stream_setpoints(self, rate_hz: float = 20.0, hold_s: float = 1.0) -> None:
        """Resend the last setpoint at rate_hz (autopilot time) until stop_streaming(), so the autopilot
        never sees a gap, whatever the camera does. A setpoint older than hold_s is replaced by a stop
        (zero velocity): a stalled control loop must not leave the vehicle flying its last velocity."""
        if not rate_hz >= MIN_STREAM_HZ:
            raise LinkError(f"stream_setpoints: rate {rate_hz} Hz is below {MIN_STREAM_HZ:g} Hz")
        self._to_autopilot()
        if self._stream_task is not None:
            self._stream_task.cancel()
        self._stream_task = self._spawn(self._stream_loop(1.0 / rate_hz, hold_s))

    def stop_streaming(self) -> None:
        """Stop resending, and forget the last setpoint."""
        if self._stream_task is not None:
            self._stream_task.cancel()
            self._stream_task = None
        self._setpoint = None

    async def _stream_loop(self, period_s: float, hold_s: float) -> None:
        async for _ in self._every(period_s):
            setpoint, now = self._setpoint, self._now()
            if setpoint is None or now is None:
                continue
            self._send_setpoint(setpoint.values if now - setpoint.t <= hold_s else (0.0, 0.0, 0.0, 0.0))

    # -- commands ------------------------------------------------------------------------------------
    async def _command(self, command: int, *params: float) -> CommandResult:
        """COMMAND_LONG to the autopilot, resent with confirmation + 1 until acked; CommandTimeout if never."""
        name = _enum_name("MAV_CMD", command, "MAV_CMD_")
        padded = (list(params) + [0.0] * 7)[:7]
        lock = self._command_locks.setdefault(command, asyncio.Lock())
        async with lock:                  # one of each command in flight: an ack names only the command
            future = asyncio.get_running_loop().create_future()
            self._pending[command] = future
            try:
                for confirmation in range(self.command_attempts):
                    self._to_autopilot().mav.command_long_send(*self.target, command, confirmation, *padded)
                    try:
                        result = await asyncio.wait_for(asyncio.shield(future), self.ack_timeout_s)
                    except asyncio.TimeoutError:
                        continue
                    return CommandResult(name, _enum_name("MAV_RESULT", result, "MAV_RESULT_"),
                                         result == mavlink.MAV_RESULT_ACCEPTED)
            finally:
                self._pending.pop(command, None)
        raise CommandTimeout(f"{name}: no COMMAND_ACK from {self.target[0]}/{self.target[1]} on {self.spec} "
                             f"after {self.command_attempts} attempts of {self.ack_timeout_s:g} s")

    async def arm(self) -> CommandResult:
        return await self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    async def disarm(self, force: bool = False) -> CommandResult:
        return await self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, DISARM_FORCE_MAGIC if force else 0.0)

    async def set_mode(self, name: str) -> CommandResult:
        """Switch to an ArduCopter mode by name (ARDUCOPTER_MODES); LinkError for any other name."""
        number = ARDUCOPTER_MODES.get(name.upper())
        if number is None:
            raise LinkError(f"set_mode: unknown mode {name!r}; known: {', '.join(ARDUCOPTER_MODES)}")
        if self.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            raise LinkError(f"set_mode: PX4 modes are not supported yet (asked for {name})")
        return await self._command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number)

    async def takeoff(self, altitude_m: float) -> CommandResult:
        """Guided takeoff to altitude_m above home (ArduCopter takes COMMAND_LONG's altitude as relative)."""
        return await self._command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m)

    async def land(self) -> CommandResult:
        return await self._command(mavlink.MAV_CMD_NAV_LAND)

    async def perform(self, request: AutopilotRequest) -> CommandResult:
        """Carry out a request of the core's mission (Command.requests)."""
        if request.kind == "set_mode":
            return await self.set_mode(str(request.value))
        if request.kind == "arm":
            return await self.arm()
        if request.kind == "disarm":
            return await self.disarm()
        if request.kind == "takeoff":
            return await self.takeoff(float(request.value))
        raise LinkError(f"perform: unknown request kind {request.kind!r}")

    async def request_streams(self, rates_hz: Mapping[str, float] | None = None) -> dict[str, CommandResult]:
        """SET_MESSAGE_INTERVAL for each message (name -> Hz of autopilot time; <= 0 turns it off).
        Defaults: DEFAULT_STREAM_RATES_HZ. Unknown names raise before anything is sent."""
        rates_hz = DEFAULT_STREAM_RATES_HZ if rates_hz is None else rates_hz
        ids = {}
        for name, hz in rates_hz.items():
            ids[name] = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
            if ids[name] is None:
                raise LinkError(f"request_streams: unknown message {name!r}")
            if not math.isfinite(hz):
                raise LinkError(f"request_streams: rate {hz!r} for {name} is not a number of Hz")
        return {name: await self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, ids[name],
                                          1e6 / hz if hz > 0 else -1)
                for name, hz in rates_hz.items()}

    async def _request_home(self) -> None:
        # ArduCopter sets home when it arms; ask at once rather than wait for the slow stream.
        try:
            await self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        except LinkError as exc:
            log.warning("HOME_POSITION request failed: %s", exc)
