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
bytes, frames that fail their checksum, unknown messages, non-finite values;
each kind is logged in one clear line (companion/bad_input.py).

Signing (MAVLink 2, with pymavlink's own): given a `Signing`, every message
out is signed, and a message in that is unsigned, wrongly signed or replayed
(its timestamp not newer than the last of its stream) is refused before it is
decoded, counted by kind and logged. The timestamp rules and the state kept
across restarts are companion/mavlink/signing.py's. pymavlink's check records a
stream's timestamp before it checks the signature, so one forged packet with a
timestamp far ahead would lock the stream out; ours checks the signature first.
"""
from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import os
import struct
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

from companion.bad_input import BadInputLog
from companion.mavlink.connection import (DEFAULT_COMPONENT, DEFAULT_CONNECTION, ConnectionSpec, LinkError,
                                          parse_connection)
from companion.mavlink.telemetry import (Attitude, Battery, Home, LocalPosition, Rangefinder, TelemetryHistory,
                                         Vehicle, rangefinder_reading)
from companion.mavlink.signing import (Signing, SigningState, UNITS_PER_S, signature_matches, start_timestamp,
                                      unix_to_timestamp)
from companion.mavlink.timeline import Timeline
from companion.core.autopilot_profile import AutopilotProfile, profile_for
from companion.core.requests import Arm, AutopilotRequest, Disarm, SetMode, Takeoff
from companion.core.pipeline import Anchor, AttitudeSetpoint, Telemetry

# mavutil picks its dialect, and so MAVLink 1 or 2, from this variable when it is imported.
os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

log = logging.getLogger(__name__)
# pymavlink logs every signature verdict at INFO ("new stream", "old timestamp"); ours are counted and logged.
logging.getLogger(mavlink.__name__).setLevel(logging.WARNING)


# Message rates in Hz of autopilot time; 0 or less turns a message off.
DEFAULT_STREAM_RATES_HZ: dict[str, float] = {
    "ATTITUDE": 50.0, "LOCAL_POSITION_NED": 30.0, "DISTANCE_SENSOR": 10.0, "EXTENDED_SYS_STATE": 5.0,
    "SYS_STATUS": 1.0, "BATTERY_STATUS": 1.0, "HOME_POSITION": 0.5, "EKF_STATUS_REPORT": 5.0, "GPS_RAW_INT": 2.0,
}   # EKF_STATUS_REPORT at 5 Hz: ArduCopter's EKF failsafe acts after 1 s of bad checks, the companion must act first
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
STREAM_RETRY_S = 1.0               # keep_streams: a stream request not acknowledged is sent again after this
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
# The same with the position used too: in BODY_NED, an offset from where the vehicle is (ArduCopter).
ANCHORED_VELOCITY_YAW_RATE_MASK = VELOCITY_YAW_RATE_MASK & ~(
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)

# SET_ATTITUDE_TARGET with the attitude and thrust used, the body rates ignored (ArduCopter takes all three or none).
ATTITUDE_ANGLES_MASK = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                        | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                        | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """(w, x, y, z) of a ZYX rotation: yaw, then pitch, then roll (rad)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


# Heartbeats that carry an autopilot's id in their autopilot field but do not come from a vehicle.
_NOT_A_VEHICLE = frozenset({
    mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GIMBAL,
    mavlink.MAV_TYPE_ADSB, mavlink.MAV_TYPE_CAMERA, mavlink.MAV_TYPE_ANTENNA_TRACKER,
})
_AUTOPILOTS = frozenset({mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_AUTOPILOT_PX4})


MAVLINK_MSG_ID_EVENT = 410     # PX4's events (refusal reasons); the pinned dialect does not have it
_INT_PARAM_FORMATS = {mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
                      mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
                      mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i"}


def decode_param(value: float, param_type: int, bit_packed: bool) -> float:
    """PARAM_VALUE's float as the parameter's value: PX4 puts an integer's bytes in the float (bit-packed),
    ArduPilot casts the integer to a float."""
    fmt = _INT_PARAM_FORMATS.get(param_type)
    if not bit_packed or fmt is None:
        return float(value)
    raw = struct.pack("<f", value)
    return float(struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0])


class CommandTimeout(LinkError):
    """A command got no COMMAND_ACK after all its attempts."""


# ArduCopter's EKF failsafe counts every check with its variances over FS_EKF_THRESH (0.8 by default) or no position,
# and lands after 1 s of them (ekf_check.cpp): the companion calls the EKF lost from there on.
EKF_FAILSAFE_VARIANCE = 0.8


@dataclass(frozen=True)
class EkfStatus:
    t: float | None
    flags: int                                    # EKF_STATUS_FLAGS
    velocity_variance: float                      # EKF_STATUS_REPORT's, on ArduPilot's scale (1: at its gate)
    position_variance: float                      # horizontal
    compass_variance: float

    @classmethod
    def uniform(cls, t: float | None, flags: int, variance: float) -> EkfStatus:
        """One variance for all three (a model's single number)."""
        return cls(t, flags, variance, variance, variance)

    @property
    def over_threshold(self) -> bool:
        """ekf_check.cpp's ekf_over_threshold at FS_EKF_THRESH 0.8: two of compass, velocity and position over it,
        or the velocity over twice it. The height's variance is not in it: a compass or a barometer alone upset
        (a steel deck, a gust on the static port) is no failsafe, and no reason to land."""
        limit = EKF_FAILSAFE_VARIANCE
        count = (self.compass_variance >= limit) + (2 if self.velocity_variance >= 2 * limit
                                                    else self.velocity_variance >= limit)
        return (self.position_variance >= limit and count >= 1) or count >= 2

    @property
    def healthy(self) -> bool:
        return (self.flags & EKF_NEEDED_FLAGS == EKF_NEEDED_FLAGS and not self.flags & mavlink.EKF_UNINITIALIZED
                and not self.over_threshold)

    @property
    def problem(self) -> str | None:
        """Why the EKF is not healthy, as the supervisor's Health carries it; None if it is."""
        if self.healthy:
            return None
        return f"EKF not healthy (flags {self.flags:#x}{', variances at failsafe level' if self.over_threshold else ''})"


@dataclass(frozen=True)
class GpsStatus:
    t: float | None
    fix_type: int                                 # GPS_RAW_INT's GPS_FIX_TYPE

    @property
    def problem(self) -> str | None:
        """A GPS that is there without a 3D fix (NO_FIX or 2D_FIX). On ArduCopter's SITL with the GPS turned off it
        read NO_FIX within 0.5 s, while the EKF dead-reckoned with its flags and variances as good as before, and
        its failsafe landed the vehicle 8.2 s later (config/ardupilot/README.md). NO_GPS (no receiver: a
        GPS-free setup) is not a problem."""
        if self.fix_type in (mavlink.GPS_FIX_TYPE_NO_FIX, mavlink.GPS_FIX_TYPE_2D_FIX):
            return f"GPS without a 3D fix (fix type {self.fix_type})"
        return None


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
    events: int = 0                 # PX4's EVENT messages (id 410, not in the pinned dialect): refusal reasons
    unsigned_refused: int = 0       # signing on: messages without a signature
    bad_signatures: int = 0         # signing on: signed, but not with our key (or altered)
    replays_refused: int = 0        # signing on: well signed, but not newer than the last of their stream


# What each counter's line in the log says.
_BAD_INPUT_KINDS = {
    "garbage_bytes": "bytes outside any MAVLink frame dropped",
    "bad_frames": "an undecodable MAVLink frame dropped",
    "unknown_messages": "a message not in the dialect dropped",
    "bad_values": "telemetry with non-finite values dropped",
    "unsigned_refused": "an unsigned message refused (signing is on)",
    "bad_signatures": "a message with a wrong signature refused",
    "replays_refused": "a replayed (or reordered) signed message refused",
}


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
    anchor: Anchor | None = None                   # also holding a position
    attitude: AttitudeSetpoint | None = None       # an attitude target instead (values unused)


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


# -- the link ----------------------------------------------------------------------------------
class MavlinkLink:
    """An asyncio MAVLink 2 link to one autopilot: telemetry snapshots, commands, setpoints, signals.

    source_system None takes the autopilot's system id, as a companion on the same vehicle should:
    a ground station then reaches us as (vehicle id, source_component).
    """

    def __init__(self, spec: ConnectionSpec | str = DEFAULT_CONNECTION, source_system: int | None = None,
                 source_component: int = DEFAULT_COMPONENT, history_s: float = 2.0,
                 ack_timeout_s: float = 1.0, command_attempts: int = 3, signing: Signing | None = None,
                 autopilot: str = "auto"):
        self.spec = spec if isinstance(spec, ConnectionSpec) else parse_connection(spec)
        self.system_id = source_system if source_system is not None else 1
        self._adopt_system_id = source_system is None
        self.component_id = source_component
        self.ack_timeout_s = ack_timeout_s
        self.command_attempts = command_attempts
        self.counters = LinkCounters()
        self.bad_input = BadInputLog(log, f"MAVLink {self.spec}", self.counters, _BAD_INPUT_KINDS)
        self.signing = signing
        # Read now, so that a state file that cannot be used fails the link before it opens.
        self._signing_state = SigningState.read(signing.state_file) \
            if signing is not None and signing.state_file is not None else None
        self._signing_start: tuple[float, int] | None = None    # (monotonic, timestamp) where the clock began
        self._signing_verdict: str | None = None
        self.timeline = Timeline()
        self.signals: asyncio.Queue[OperatorSignal] = asyncio.Queue()
        self.target: tuple[int, int] | None = None         # the autopilot's (system, component)
        self.autopilot: int | None = None                  # MAV_AUTOPILOT of its heartbeat
        self._forced_autopilot = autopilot
        profile_for(0, autopilot)                          # a bad name fails here, before any connection
        self.profile: AutopilotProfile | None = None       # from its heartbeat, or forced
        self._event_mono: float | None = None              # the last EVENT message
        self.history = TelemetryHistory(history_s)
        self.battery: Battery | None = None
        self.ekf: EkfStatus | None = None                  # None: the autopilot does not report it
        self.gps: GpsStatus | None = None                  # None: no GPS_RAW_INT yet
        self._conn = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed_reason: str | None = None
        self._reader_fd: int | None = None
        self._tasks: set[asyncio.Task] = set()
        self.streams_pending: set[str] = set()            # keep_streams: requests not acknowledged yet
        self._stream_task: asyncio.Task | None = None
        self._setpoint: _Setpoint | None = None
        self._autopilot_seen: asyncio.Future | None = None
        self._pending: dict[int, asyncio.Future] = {}
        self._command_locks: dict[int, asyncio.Lock] = {}
        self._timesync_sent: deque[int] = deque(maxlen=8)
        self._heartbeat_mono: float | None = None
        self._params: dict[str, asyncio.Future] = {}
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
            "GPS_RAW_INT": self._on_gps_raw_int,
            "COMMAND_ACK": self._on_command_ack,
            "TIMESYNC": self._on_timesync,
            "STATUSTEXT": self._on_statustext,
            "SYSTEM_TIME": self._on_system_time,
            "GLOBAL_POSITION_INT": self._on_global_position,
            "PARAM_VALUE": self._on_param_value,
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
        if self.signing is not None:
            self._setup_signing()
            self._spawn(self._persist_signing_loop())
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
            if self.signing is not None:
                self._persist_signing(clean=True)
            self._conn.close()
            self._conn = None

    async def wait_closed(self) -> None:
        """After close(): until every task it cancelled has finished (a loop closed before that warns
        "Task was destroyed but it is pending" for each)."""
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)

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

    # -- signing --------------------------------------------------------------------------------
    def _setup_signing(self) -> None:
        s, state = self.signing, self._signing_state
        start = start_timestamp(state, s.persist_period_s) if state is not None else 0
        self._signing_start = (time.monotonic(), start)
        self._conn.setup_signing(s.key, sign_outgoing=True, allow_unsigned_callback=self._refuse_unverified,
                                 initial_timestamp=start, link_id=s.link_id)
        mav = self._conn.mav
        if state is not None:
            mav.signing.stream_timestamps.update(state.streams)
        check_timestamp = mav.check_signature

        def check_signature(msgbuf, source_system: int, source_component: int) -> bool:
            if not signature_matches(s.key, msgbuf):
                self._signing_verdict = "bad_signatures"
                return False
            if not check_timestamp(msgbuf, source_system, source_component):
                self._signing_verdict = "replays_refused"
                return False
            return True

        mav.check_signature = check_signature
        log.info("MAVLink %s: signing on (link id %d), timestamp starts at %d%s", self.spec, s.link_id, start,
                 "" if state is not None else " (no saved state: it follows the autopilot's once heard)")

    def _refuse_unverified(self, mav, msg_id: int) -> bool:
        """pymavlink asks whether to take a message that is unsigned or failed its check: never."""
        kind, self._signing_verdict = self._signing_verdict or "unsigned_refused", None
        entry = mavlink.mavlink_map.get(msg_id)
        self.bad_input.note(kind, f"{entry.msgname if entry is not None else msg_id}")
        return False

    def _advance_signing_clock(self) -> None:
        """Our timestamp moves on with the monotonic clock, never behind what pymavlink has made it."""
        if self._signing_start is None or self._conn is None:
            return
        mono0, start = self._signing_start
        signing = self._conn.mav.signing
        signing.timestamp = max(signing.timestamp, start + int((time.monotonic() - mono0) * UNITS_PER_S))

    def _persist_signing(self, clean: bool = False) -> None:
        if self.signing.state_file is None or self._conn is None:
            return
        self._advance_signing_clock()
        signing = self._conn.mav.signing
        state = SigningState(signing.timestamp, dict(signing.stream_timestamps), clean)
        try:
            state.write(self.signing.state_file)
        except LinkError as exc:
            log.error("%s", exc)

    async def _persist_signing_loop(self) -> None:
        while True:
            await asyncio.sleep(self.signing.persist_period_s)
            self._persist_signing()

    # -- the clock ------------------------------------------------------------------------------
    def autopilot_time(self) -> float:
        """Now on the autopilot's timeline, in seconds since its boot."""
        t = self.timeline.at(time.monotonic())
        if t is None:
            raise LinkError(f"autopilot time on {self.spec} is not known yet: no timestamped message so far")
        return t

    async def wait_for_clock(self, timeout_s: float) -> None:
        """Until autopilot_time() can answer (a timestamped message has come); LinkError after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while self._now() is None:
            if time.monotonic() >= deadline or self._closed_reason is not None:
                raise LinkError(self._closed_reason or f"no timestamped message from the autopilot on {self.spec} "
                                                       f"within {timeout_s:g} s of its heartbeat")
            await asyncio.sleep(0.01)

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
        return self.history.attitudes.latest

    @property
    def local_position(self) -> LocalPosition | None:
        return self.history.positions.latest

    @property
    def rangefinder(self) -> Rangefinder | None:
        return self.history.ranges.latest

    @property
    def vehicle(self) -> Vehicle | None:
        return self.history.vehicle

    @property
    def home(self) -> Home | None:
        return self.history.home

    def telemetry_at(self, t: float) -> Telemetry:
        """Telemetry for the core at time t (a frame's capture time); see TelemetryHistory.at."""
        return self.history.at(t)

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
            self.bad_input.note("bad_frames", f"parser error: {exc}")
            return
        for msg in messages:
            self._dispatch(msg, mono)

    def _dispatch(self, msg, mono: float) -> None:
        c = self.counters
        if isinstance(msg, mavlink.MAVLink_bad_data):
            if msg.reason == "Bad prefix":
                self.bad_input.note("garbage_bytes", f"{len(msg.data)} bytes", len(msg.data))
            elif msg.reason != "Invalid signature":       # those are counted by _refuse_unverified
                self.bad_input.note("bad_frames", msg.reason)
            return
        if isinstance(msg, mavlink.MAVLink_unknown):
            if msg.get_msgId() == MAVLINK_MSG_ID_EVENT:      # PX4's refusal reasons: expected, not bad input
                c.events += 1
                self._event_mono = mono
                return
            frame = bytes(msg.data)                       # the whole frame: v2 header, then the payload
            self.bad_input.note("unknown_messages", msg.get_type().replace("UNKNOWN_", "message id ")
                                + (f" from {frame[5]}/{frame[6]}" if len(frame) > 6 else ""))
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
        self.profile = profile_for(msg.autopilot, self._forced_autopilot)
        if self.profile.autopilot_id != msg.autopilot:
            log.warning("MAVLink %s: autopilot field %d, but the configuration forces the %s profile", self.spec,
                        msg.autopilot, self.profile.name)
        if self._adopt_system_id:
            self.system_id = self._conn.mav.srcSystem = source[0]
        log.info("MAVLink %s: autopilot %d/%d", self.spec, *source)
        if self._autopilot_seen is not None and not self._autopilot_seen.done():
            self._autopilot_seen.set_result(source)
        if self.signing is not None:
            self._spawn(self._request_message("SYSTEM_TIME"))   # its GPS time, for our signing timestamp

    def _clock_sample(self, mono: float, ap_s: float) -> None:
        if self.timeline.add(mono, ap_s):
            # Everything stamped on the old timeline is now meaningless, and home is set anew.
            self.counters.autopilot_reboots += 1
            self.history.clear()
            log.warning("MAVLink %s: the autopilot's clock went back to %.3f s: it rebooted", self.spec, ap_s)

    # -- message handlers ------------------------------------------------------------------------
    def _on_heartbeat(self, msg, mono: float) -> None:
        rate = self.timeline.rate
        if self._heartbeat_mono is not None:
            gap_s = (mono - self._heartbeat_mono) * rate
            self.counters.heartbeats_missed += max(round(gap_s / HEARTBEAT_PERIOD_S) - 1, 0)
        self._heartbeat_mono = mono
        was_armed = self.history.vehicle is not None and self.history.vehicle.armed
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.history.vehicle = Vehicle(
            self.timeline.at(mono), armed, msg.custom_mode, self.profile.mode_name(msg.custom_mode),
            self.history.vehicle.landed_state if self.history.vehicle is not None else 0, msg.system_status)
        if armed and not was_armed:
            # ArduCopter sets home when it arms; ask at once rather than wait for the slow stream.
            self._spawn(self._request_message("HOME_POSITION"))

    def _on_attitude(self, msg, mono: float) -> None:
        values = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if not _finite(*values):
            self.bad_input.note("bad_values", msg.get_type())
            return
        self.history.attitudes.add(Attitude(msg.time_boot_ms / 1000.0, *values[:3], values[3:]))

    def _on_local_position(self, msg, mono: float) -> None:
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        if not _finite(*values):
            self.bad_input.note("bad_values", msg.get_type())
            return
        self.history.positions.add(LocalPosition(msg.time_boot_ms / 1000.0, values[:3], values[3:]))

    def _on_distance_sensor(self, msg, mono: float) -> None:
        if msg.orientation != mavlink.MAV_SENSOR_ROTATION_PITCH_270:
            self.counters.ignored += 1    # not looking down: not a height
            return
        self.history.ranges.add(rangefinder_reading(msg.time_boot_ms / 1000.0, msg.current_distance,
                                             msg.min_distance, msg.max_distance))

    def _on_extended_sys_state(self, msg, mono: float) -> None:
        if self.history.vehicle is not None:
            self.history.vehicle = dataclasses.replace(self.history.vehicle, t=self.timeline.at(mono), landed_state=msg.landed_state)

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
            self.bad_input.note("bad_values", msg.get_type())
            return
        self.ekf = EkfStatus(self.timeline.at(mono), msg.flags, msg.velocity_variance, msg.pos_horiz_variance,
                             msg.compass_variance)

    def _on_gps_raw_int(self, msg, mono: float) -> None:
        self.gps = GpsStatus(self.timeline.at(mono), int(msg.fix_type))

    def _on_home_position(self, msg, mono: float) -> None:
        if not _finite(msg.x, msg.y, msg.z):
            self.bad_input.note("bad_values", msg.get_type())
            return
        self.history.home = Home(self.timeline.at(mono), (msg.x, msg.y, msg.z))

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

    def _on_system_time(self, msg, mono: float) -> None:
        # The autopilot's UTC (from GPS; 0 until it has one): our signing timestamp is never behind it.
        if self._signing_start is not None and msg.time_unix_usec > 0:
            signing = self._conn.mav.signing
            signing.timestamp = max(signing.timestamp, unix_to_timestamp(msg.time_unix_usec / 1e6))

    def _on_global_position(self, msg, mono: float) -> None:
        # PX4's local z is not 0 on the ground and its home drifts between arms: its height above home is
        # relative_alt. ArduPilot's comes from home and local position, as before.
        if self.profile is not None and self.profile.height_from_relative_alt:
            self.history.relative_alt = (self.timeline.at(mono), msg.relative_alt / 1000.0)

    def _on_param_value(self, msg, mono: float) -> None:
        future = self._params.get(msg.param_id)
        if future is not None and not future.done():
            future.set_result(decode_param(msg.param_value, msg.param_type, self.profile.params_bit_packed))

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
        if self.signing is not None:
            self._persist_signing()       # before acting on it: a replay after a crash must find it recorded
        self.signals.put_nowait(OperatorSignal(name, *source, msg.command))

    # -- writing ----------------------------------------------------------------------------------
    async def _heartbeat_loop(self) -> None:
        self._send_heartbeat()
        async for _ in self._every(HEARTBEAT_PERIOD_S):
            self._send_heartbeat()

    def _send_heartbeat(self) -> None:
        self._advance_signing_clock()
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
    def send_velocity_level(self, v_fwd: float, v_right: float, v_down: float, yaw_rate: float = 0.0,
                            anchor: Anchor | None = None) -> None:
        """A velocity setpoint in the level frame (m/s; yaw rate rad/s), which is ArduCopter's BODY_NED.
        With an anchor it also holds a position: ArduCopter takes a BODY_NED position as an offset from the
        vehicle's own when the message arrives (a position+velocity target); only for an autopilot whose profile
        says `anchors_position`. Fire and forget: setpoints are not acked."""
        values = (v_fwd, v_right, v_down, yaw_rate)
        if not _finite(*values, *(anchor.offset if anchor else ())):
            raise LinkError(f"send_velocity_level: non-finite setpoint {values} anchor {anchor}")
        now = self._now()
        self._setpoint = _Setpoint(values, now if now is not None else 0.0, anchor)
        self._send_setpoint(values, anchor)

    def _send_setpoint(self, values: tuple[float, float, float, float], anchor: Anchor | None = None) -> None:
        v_fwd, v_right, v_down, yaw_rate = values
        mask = VELOCITY_YAW_RATE_MASK if anchor is None else ANCHORED_VELOCITY_YAW_RATE_MASK
        self._to_autopilot().mav.set_position_target_local_ned_send(
            self._time_boot_ms(), *self.target, mavlink.MAV_FRAME_BODY_NED, mask,
            *(anchor.offset if anchor else (0.0, 0.0, 0.0)), v_fwd, v_right, v_down, 0.0, 0.0, 0.0, 0.0, yaw_rate)

    def send_attitude(self, target: AttitudeSetpoint) -> None:
        """SET_ATTITUDE_TARGET: the lean and heading as a quaternion, no body rates, the thrust as ArduCopter's
        GUIDED and GUIDED_NOGPS read it (a climb rate). Streamed like a velocity setpoint; once older than the
        stream's hold, it is replaced by level at the same heading with no climb."""
        values = (target.roll, target.pitch, target.yaw, target.thrust)
        if not _finite(*values) or not 0.0 <= target.thrust <= 1.0:
            raise LinkError(f"send_attitude: not a usable attitude target {target}")
        now = self._now()
        self._setpoint = _Setpoint((0.0, 0.0, 0.0, 0.0), now if now is not None else 0.0, attitude=target)
        self._send_attitude(target)

    def _send_attitude(self, target: AttitudeSetpoint) -> None:
        self._to_autopilot().mav.set_attitude_target_send(
            self._time_boot_ms(), *self.target, ATTITUDE_ANGLES_MASK,
            euler_to_quaternion(target.roll, target.pitch, target.yaw), 0.0, 0.0, 0.0, target.thrust)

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
            fresh = now - setpoint.t <= hold_s
            if setpoint.attitude is not None:
                self._send_attitude(setpoint.attitude if fresh else
                                    dataclasses.replace(setpoint.attitude, roll=0.0, pitch=0.0, thrust=0.5))
            elif fresh:
                self._send_setpoint(setpoint.values, setpoint.anchor)
            else:
                self._send_setpoint((0.0, 0.0, 0.0, 0.0))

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
        """Switch to a mode by the autopilot's name for it (its profile's: GUIDED, AUTO.LOITER...); LinkError
        for a name it does not know. The ack is not the switch: PX4 acks OFFBOARD and stays where it was
        without a setpoint stream. The heartbeat tells."""
        try:
            params = self._profile().set_mode_params(name)
        except ValueError as exc:
            raise LinkError(f"set_mode: {exc}") from None
        return await self._command(mavlink.MAV_CMD_DO_SET_MODE, *params)

    async def takeoff(self, altitude_m: float) -> CommandResult:
        """Guided takeoff to altitude_m above home (ArduCopter takes COMMAND_LONG's altitude as relative)."""
        if self._profile().climbs_with_setpoints:
            raise LinkError("takeoff: the PX4 profile climbs in OFFBOARD (NAV_TAKEOFF's param7 is AMSL)")
        return await self._command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m)

    def _profile(self) -> AutopilotProfile:
        """The autopilot's profile; before its heartbeat, the forced one (ArduPilot's with "auto")."""
        return self.profile or profile_for(0, self._forced_autopilot)

    async def read_param(self, name: str, timeout_s: float | None = None) -> float:
        """One parameter's value (PARAM_REQUEST_READ), integers decoded as the autopilot packs them;
        CommandTimeout if it never answers."""
        future = self._params.get(name)
        if future is None or future.done():
            future = self._params[name] = asyncio.get_running_loop().create_future()
        try:
            for _ in range(self.command_attempts):
                self._to_autopilot().mav.param_request_read_send(*self.target, name.encode("ascii"), -1)
                try:
                    return await asyncio.wait_for(asyncio.shield(future), timeout_s or self.ack_timeout_s)
                except asyncio.TimeoutError:
                    continue
        finally:
            self._params.pop(name, None)
        raise CommandTimeout(f"PARAM_REQUEST_READ {name}: no PARAM_VALUE from {self.target[0]}/{self.target[1]} "
                             f"on {self.spec} after {self.command_attempts} attempts")

    def event_since(self, seconds: float) -> bool:
        """An EVENT message (PX4's refusal reasons, which this pymavlink cannot decode) came in the last seconds."""
        return self._event_mono is not None and time.monotonic() - self._event_mono <= seconds

    async def land(self) -> CommandResult:
        return await self._command(mavlink.MAV_CMD_NAV_LAND)

    async def perform(self, request: AutopilotRequest) -> CommandResult:
        """Carry out a request of the core's mission (Command.requests)."""
        if isinstance(request, SetMode):
            return await self.set_mode(request.mode)
        if isinstance(request, Arm):
            return await self.arm()
        if isinstance(request, Disarm):
            return await self.disarm()
        if isinstance(request, Takeoff):
            return await self.takeoff(request.altitude_m)
        raise LinkError(f"perform: unknown request {request!r}")

    async def request_streams(self, rates_hz: Mapping[str, float] | None = None) -> dict[str, CommandResult]:
        """SET_MESSAGE_INTERVAL for each message (name -> Hz of autopilot time; <= 0 turns it off), one after
        the other; CommandTimeout if one is never acknowledged. Defaults: DEFAULT_STREAM_RATES_HZ. Unknown names
        raise before anything is sent."""
        return {name: await self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, *params)
                for name, params in _stream_requests(rates_hz).items()}

    def keep_streams(self, rates_hz: Mapping[str, float] | None = None) -> None:
        """request_streams in the background: a message not acknowledged is asked for again every
        STREAM_RETRY_S until it is (streams_pending names those still waiting). Over a radio losing 10 % each
        way, the requests one after the other with their 1 s ack timeouts took 2-5 s, and a request that lost
        all its attempts tore the connection down to start again; the telemetry is what the preflight checks
        wait for, not the acks. Unknown names raise at once."""
        requests = _stream_requests(rates_hz)
        self.streams_pending = set(requests)
        self._spawn(self._keep_streams(requests))

    async def _keep_streams(self, requests: dict[str, tuple[float, float]]) -> None:
        while True:
            for name, params in requests.items():
                if name not in self.streams_pending:
                    continue
                try:
                    result = await self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, *params)
                except CommandTimeout:
                    continue
                self.streams_pending.discard(name)
                if not result.accepted:
                    log.warning("MAVLink %s: the autopilot refused the %s stream (%s)", self.spec, name, result.result)
            if not self.streams_pending:
                return
            log.warning("MAVLink %s: stream requests not acknowledged (%s); asking again in %g s", self.spec,
                        ", ".join(sorted(self.streams_pending)), STREAM_RETRY_S)
            await asyncio.sleep(STREAM_RETRY_S)

    async def _request_message(self, name: str) -> None:
        try:
            await self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, getattr(mavlink, f"MAVLINK_MSG_ID_{name}"))
        except LinkError as exc:
            log.warning("%s request failed: %s", name, exc)


def _stream_requests(rates_hz: Mapping[str, float] | None) -> dict[str, tuple[float, float]]:
    """SET_MESSAGE_INTERVAL's (message id, interval in us; -1: off) for each name -> Hz (default
    DEFAULT_STREAM_RATES_HZ); LinkError for an unknown message or a rate that is not a number."""
    rates_hz = DEFAULT_STREAM_RATES_HZ if rates_hz is None else rates_hz
    requests = {}
    for name, hz in rates_hz.items():
        message_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
        if message_id is None:
            raise LinkError(f"request_streams: unknown message {name!r}")
        if not math.isfinite(hz):
            raise LinkError(f"request_streams: rate {hz!r} for {name} is not a number of Hz")
        requests[name] = (float(message_id), 1e6 / hz if hz > 0 else -1.0)
    return requests
