"""MAVLink 2 message signing: the key file, the timestamp rules, and the state kept across restarts.

No pymavlink here (link.py applies this to pymavlink's signing); what is here is ours:

- The key is 32 bytes in a file named by the configuration (`service.link.signing.key_file`), never in
  the configuration itself. The file holds the 32 bytes raw, or as 64 hex digits (`openssl rand -hex 32`).
  It must be a regular file that other users cannot read or write, and that the group cannot write
  (mode 600, or 640 with the service's group): anyone who reads it can command the drone.
- The signing timestamp counts 10 µs units since 2015-01-01 00:00 UTC (MAVLink's signing spec). It never
  comes from this computer's wall clock, which may be wrong: a Raspberry Pi without a real-time clock
  boots with an old time, and every packet it signed with it would be refused as a replay. It starts from
  the persisted value plus a margin (`start_timestamp`; none after a clean stop), advances with the monotonic clock, and is raised
  to whatever the autopilot's timeline says: the timestamps of its signed packets (pymavlink takes the
  larger of its own and every good one it receives) and SYSTEM_TIME's GPS time.
- The state (our timestamp, and the last timestamp of every signed stream we accepted) is written
  periodically, on each operator command and when the link closes, so that a packet accepted before a
  restart is refused as a replay after it (`SigningState`).
"""
from __future__ import annotations

import hashlib
import json
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path

from companion.mavlink.connection import LinkError

SIGNING_EPOCH_UNIX_S = 1_420_070_400        # 2015-01-01 00:00:00 UTC
UNITS_PER_S = 100_000                       # the timestamp's unit is 10 µs
MAX_TIMESTAMP = 2**48 - 1                   # 48 bits on the wire
KEY_BYTES = 32
SIGNATURE_BYTES = 6                         # the last 6 bytes of a signed frame
# The timestamp advances by at most this much between writes, beyond the period itself: one unit per
# packet sent (pymavlink adds one to it for each), and a second of slack.
MARGIN_S = 1.0


class SigningError(LinkError):
    """Signing cannot be set up: the key file or the state file cannot be used."""


@dataclass(frozen=True)
class SigningSettings:
    """`service.link.signing`; absent, the link is not signed."""

    key_file: str = ""                        # required: the secret key's file (see the module's text)
    state_file: str = ""                      # required: where the timestamps persist (e.g. /var/lib/companion/)
    link_id: int = 1                          # our link's id in every signature (0..255)
    persist_period_s: float = 10.0            # wall-clock seconds between writes of the state

    def __post_init__(self) -> None:
        for name in ("key_file", "state_file"):
            if not getattr(self, name):
                raise ValueError(f"signing.{name}: required when signing is on")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"signing.link_id: must be 0..255, got {self.link_id}")
        if not self.persist_period_s > 0:
            raise ValueError(f"signing.persist_period_s: must be > 0, got {self.persist_period_s}")


@dataclass(frozen=True)
class Signing:
    """What a link needs to sign and check: the key itself, read once, and where its state lives."""

    key: bytes
    link_id: int = 1
    state_file: Path | None = None            # None: nothing persists (a one-shot client such as `companion signal`)
    persist_period_s: float = 10.0

    @classmethod
    def from_settings(cls, settings: SigningSettings) -> Signing:
        return cls(load_key(settings.key_file), settings.link_id, Path(settings.state_file), settings.persist_period_s)

    def __repr__(self) -> str:               # never the key in a log line or a traceback
        return f"Signing(link_id={self.link_id}, state_file={self.state_file})"


def load_key(path: str | Path) -> bytes:
    """The 32-byte key from its file; SigningError saying what is wrong with the file otherwise."""
    where = f"signing key {path}"
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise SigningError(f"{where}: no such file") from None
    except OSError as exc:
        raise SigningError(f"{where}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningError(f"{where}: not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o007 or mode & 0o020:
        raise SigningError(f"{where}: mode {mode:o} lets other users read or change it; "
                           f"chmod 600 (or 640 for the service's group)")
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise SigningError(f"{where}: cannot read it: {exc.strerror}") from None
    if len(data) == KEY_BYTES:
        key = data
    else:
        text = data.strip()
        try:
            key = bytes.fromhex(text.decode("ascii")) if len(text) == 2 * KEY_BYTES else None
        except (UnicodeDecodeError, ValueError):
            key = None
        if key is None:
            raise SigningError(f"{where}: {len(data)} bytes; expected {KEY_BYTES} raw bytes or "
                               f"{2 * KEY_BYTES} hex digits")
    if key == bytes(KEY_BYTES):
        raise SigningError(f"{where}: all zeros, which MAVLink takes as 'signing off'")
    return key


def signature_matches(key: bytes, frame: bytes | bytearray) -> bool:
    """Is a signed frame's signature (its last 6 bytes) the one key gives it? MAVLink 2: the first 48 bits
    of SHA-256 over the key and the frame up to the signature (header, payload, CRC, link id, timestamp)."""
    digest = hashlib.sha256(key + bytes(frame[:-SIGNATURE_BYTES])).digest()
    return digest[:SIGNATURE_BYTES] == bytes(frame[-SIGNATURE_BYTES:])


def unix_to_timestamp(unix_s: float) -> int:
    """A UTC time (seconds since 1970) as a signing timestamp."""
    return min(max(int((unix_s - SIGNING_EPOCH_UNIX_S) * UNITS_PER_S), 0), MAX_TIMESTAMP)


def start_timestamp(state: SigningState, persist_period_s: float) -> int:
    """Where our timestamp starts: past anything we can have sent since the last write (it advances by
    UNITS_PER_S a second), so the autopilot, which remembers our stream, does not refuse us as a replay.
    After a clean stop the state holds the last timestamp itself; after a crash we may have sent up to a
    period's worth more."""
    margin = 1 if state.clean else int((persist_period_s + MARGIN_S) * UNITS_PER_S)
    return min(state.timestamp + margin, MAX_TIMESTAMP)


StreamKey = tuple[int, int, int]              # (link id, system, component), as pymavlink keys its streams


@dataclass
class SigningState:
    timestamp: int = 0                        # our own, as last written
    streams: dict[StreamKey, int] = field(default_factory=dict)   # the last accepted timestamp of each stream
    clean: bool = False                       # written as the link closed: nothing was sent after it

    @classmethod
    def read(cls, path: Path) -> SigningState | None:
        """The state written last; None if there is none yet (the first start). A file that exists but
        cannot be used is an error, not a fresh start: starting afresh would accept replays."""
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise SigningError(f"signing state {path}: {exc.strerror}") from None
        except ValueError:
            raise SigningError(f"signing state {path}: not valid JSON; if it is lost, delete it "
                               f"(replays of packets seen before are then possible for a minute)") from None
        try:
            timestamp = _timestamp(data["timestamp"])
            streams = {(int(a), int(b), int(c)): _timestamp(t) for a, b, c, t in data["streams"]}
            clean = data.get("clean", False)
            if not isinstance(clean, bool):
                raise ValueError(clean)
        except (KeyError, TypeError, ValueError):
            raise SigningError(f"signing state {path}: expected {{'timestamp': N, 'streams': "
                               f"[[link_id, system, component, N], ...]}}") from None
        return cls(timestamp, streams, clean)

    def write(self, path: Path) -> None:
        """Atomically: a crash while writing leaves the previous state, never half of one."""
        tmp = path.with_name(path.name + ".tmp")
        data = {"timestamp": self.timestamp, "clean": self.clean,
                "streams": [[*key, t] for key, t in sorted(self.streams.items())]}
        try:
            with open(tmp, "w") as f:
                json.dump(data, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except OSError as exc:
            raise SigningError(f"signing state {path}: cannot write it: {exc.strerror}") from None


def _timestamp(value: object) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= MAX_TIMESTAMP:
        raise ValueError(value)
    return value
