"""What the companion did, on disk: a CSV log per flight, and a recording of frames for `companion replay`.

Both are bounded so that they never fill the disk, and neither ever raises into
the flight loop once running: a failed write (disk full, no permission, the
folder is a file) is counted in `errors` and logged once per flight, and the
rows it concerned are lost.

Flight log: one CSV file per flight, ``flight-NNNN-YYYYmmdd-HHMMSS.csv`` in its
folder, NNNN counting up over the folder's flights and the time the flight's
start as the caller gives it (this module reads no clock). Files are ordered by
NNNN, not by their times, because a companion computer without a real-time
clock may boot with its wall clock in the past. A first line ``# ...`` names
the timeline of t; then the header and one row per command. Rows stop when the
next one would take the file past max_bytes_per_flight, and a last line
``# truncated ...`` says so. Before a flight starts, the oldest flight files
are deleted until the new one fits under max_total_bytes at its full size.
Empty cells are values that did not exist (no detection, no local position).

Columns (SI units; frames as DESIGN.md "Conventions"):
    t                        the command's time, s, on the timeline named in the first line
    state                    mission state
    error_x, error_y         what the controller acted on: platform - UAV, level frame (fwd, right), m
    target_x, target_y       the predicted target in the world (north, east), m
    p_level_x, _y, _z        the platform measured in this frame, level frame (fwd, right, down), m
    detected, confidence     1/0, and the detector's confidence 0..1
    height_m, height_source  height above the deck and where it came from (deck, ground, altitude)
    cmd_v_fwd, _right, _down the velocity command, level frame, m/s
    requests, events         ;-separated (a request as kind=value, e.g. set_mode=GUIDED)
    uav_n, uav_e, uav_d      LOCAL_POSITION_NED, m
    roll, pitch, yaw         rad
    range_m                  the rangefinder reading
    landed_state, armed, mode  MAV_LANDED_STATE, 1/0, ArduCopter mode name
    cmd_roll, _pitch, _thrust  the attitude command instead of a velocity (the EKF lost): rad, and the thrust 0..1

Recording (`Recorder`, read back by `read_recording`): a folder with
``frames/NNNNNNNN.png`` and ``recording.jsonl``, one JSON object a line:
{"seq", "t", "t_source", "image" (the PNG's path in the folder), "telemetry"
(the `Telemetry` fields; range_age_s null when infinite)}. PNG, because it is
lossless: a replay detects on exactly the pixels the flight saw. It is written
with zlib level 1, which keeps encoding a VGA frame to a few milliseconds
where the default level takes several times as long for little gain on disk.
At max_bytes (frames and index together) recording stops with a last line
{"truncated": true, "max_bytes": N}.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import math
import queue
import re
import threading
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path

import cv2

from companion.camera import Frame
from companion.core.pipeline import Command, Telemetry

log = logging.getLogger(__name__)

COLUMNS = (
    "t", "state", "error_x", "error_y", "target_x", "target_y", "p_level_x", "p_level_y", "p_level_z",
    "detected", "confidence", "height_m", "height_source", "cmd_v_fwd", "cmd_v_right", "cmd_v_down",
    "requests", "events", "uav_n", "uav_e", "uav_d", "roll", "pitch", "yaw", "range_m",
    "landed_state", "armed", "mode", "cmd_roll", "cmd_pitch", "cmd_thrust",
)
MIN_FLIGHT_BYTES = 1024         # room for the first lines, a row and the truncation line
_FLIGHT_FILE = re.compile(r"flight-(\d+)-.*\.csv")


def _num(value: float | None) -> str:
    # 9 significant digits keep 0.1 ms on a timeline that has run for hours.
    return "" if value is None else format(value, ".9g")


def _nums(values, n: int) -> list[str]:
    return [""] * n if values is None else [_num(v) for v in values]


def _row(command: Command, telemetry: Telemetry) -> list[str]:
    c, tel = command, telemetry
    d, m, e, h = c.detection, c.measurement, c.estimate, c.height
    return [
        _num(c.t), c.state.value, *_nums(c.error_level, 2), *_nums(e.target_world if e else None, 2),
        *_nums(m.p_level if m else None, 3), "1" if d else "0", _num(d.confidence if d else None),
        _num(h.height_m if h else None), h.source if h else "", *_nums(c.v_level, 3),
        ";".join(str(r) for r in c.requests), ";".join(str(e) for e in c.events),
        *_nums(tel.p_local, 3), _num(tel.roll), _num(tel.pitch), _num(tel.yaw), _num(tel.range_m),
        str(tel.landed_state), "1" if tel.armed else "0", tel.mode,
        *_nums((c.attitude.roll, c.attitude.pitch, c.attitude.thrust) if c.attitude else None, 3),
    ]


def _csv_line(cells: list[str] | tuple[str, ...]) -> bytes:
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerow(cells)
    return out.getvalue().encode()


class _Reporter:
    """Counts errors; logs the first of each stretch (a flight, a recording) and stays quiet after it."""

    def __init__(self, what: str):
        self.what = what
        self.errors = 0
        self.last_error: str | None = None
        self._reported = False

    def error(self, reason: str) -> None:
        self.errors += 1
        self.last_error = reason
        if not self._reported:
            self._reported = True
            log.error("%s: %s (further errors are counted, not logged)", self.what, reason)

    def lost(self, reason: str) -> None:
        """A row or frame lost: after an earlier error of this stretch it is counted under that cause."""
        if self._reported:
            self.errors += 1
        else:
            self.error(reason)

    def rearm(self) -> None:
        self._reported = False


class FlightLog:
    """One CSV per flight; see the module docstring. Never raises once constructed."""

    def __init__(self, folder: str | Path, max_bytes_per_flight: int = 50_000_000,
                 max_total_bytes: int = 1_000_000_000, clock_name: str = "autopilot"):
        if max_bytes_per_flight < MIN_FLIGHT_BYTES:
            raise ValueError(f"max_bytes_per_flight: must be at least {MIN_FLIGHT_BYTES}, got {max_bytes_per_flight}")
        if max_total_bytes < max_bytes_per_flight:
            raise ValueError(f"max_total_bytes: must be at least max_bytes_per_flight ({max_bytes_per_flight}), "
                             f"got {max_total_bytes}")
        self.folder = Path(folder)
        self.max_bytes_per_flight = max_bytes_per_flight
        self.max_total_bytes = max_total_bytes
        self.clock_name = clock_name
        self.path: Path | None = None           # the current flight's file
        self.rows_written = 0                   # this flight
        self.rows_dropped = 0                   # this flight, past the cap
        self.truncated = False
        self.deleted_files = 0                  # old flights removed for room, over this log's life
        self._reporter = _Reporter(f"flight log in {self.folder}")
        self._file = None
        self._bytes = 0
        # Its length is kept free from the first row on, so the file ends with it within the cap.
        self._truncation_line = (f"# truncated: this flight's log reached its cap of {max_bytes_per_flight}"
                                 " bytes; later rows were not written\n").encode()

    @property
    def errors(self) -> int:
        return self._reporter.errors

    @property
    def last_error(self) -> str | None:
        return self._reporter.last_error

    def start_flight(self, started: datetime) -> Path | None:
        """Open the file of a flight that started at `started` (wall clock, for the name); None on error."""
        self.end_flight()
        self._reporter.rearm()
        self.rows_written = self.rows_dropped = 0
        self.truncated = False
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            flights = self._flights()
            self._make_room(flights)
            number = max(flights, default=0) + 1
            self.path = self.folder / f"flight-{number:04d}-{started:%Y%m%d-%H%M%S}.csv"
            self._file = open(self.path, "xb")
        except OSError as exc:
            self._file = None
            self._reporter.error(f"cannot start a flight log: {exc.strerror or exc}")
            return None
        self._bytes = 0
        first = f"# companion flight log; t in seconds on the {self.clock_name} timeline; started {started.isoformat()}\n"
        if self._put(first.encode() + _csv_line(COLUMNS)):
            return self.path
        return None

    def write(self, command: Command, telemetry: Telemetry) -> None:
        if self.truncated:
            self.rows_dropped += 1
            return
        if self._file is None:
            self._reporter.lost("no flight log open: start_flight() was not called")
            return
        try:
            line = _csv_line(_row(command, telemetry))
        except (AttributeError, TypeError, ValueError) as exc:     # a malformed command is lost, not fatal
            self._reporter.error(f"cannot format a row: {exc}")
            return
        if self._bytes + len(line) + len(self._truncation_line) > self.max_bytes_per_flight:
            self.truncated = True
            self.rows_dropped += 1
            if self._put(self._truncation_line):
                log.warning("flight log %s reached its cap of %d bytes: no more rows this flight",
                            self.path, self.max_bytes_per_flight)
            self._close()
            return
        if self._put(line):
            self.rows_written += 1

    def end_flight(self) -> None:
        self._close()

    def _put(self, data: bytes) -> bool:
        try:
            self._file.write(data)
            # Every row reaches the OS at once, so a crash loses nothing and a full disk shows at this row.
            self._file.flush()
        except OSError as exc:
            self._reporter.error(f"cannot write {self.path}: {exc.strerror or exc}")
            self._close()
            return False
        self._bytes += len(data)
        return True

    def _close(self) -> None:
        if self._file is None:
            return
        file, self._file = self._file, None
        try:
            file.close()
        except OSError as exc:
            self._reporter.error(f"cannot close {self.path}: {exc.strerror or exc}")

    def _flights(self) -> dict[int, Path]:
        found = {}
        for path in self.folder.iterdir():
            match = _FLIGHT_FILE.fullmatch(path.name)
            if match and path.is_file():
                found[int(match.group(1))] = path
        return found

    def _make_room(self, flights: dict[int, Path]) -> None:
        """Delete the oldest flights until a new one at its full size fits under max_total_bytes."""
        sizes = {n: p.stat().st_size for n, p in flights.items()}
        total = sum(sizes.values())
        for n in sorted(flights):
            if total + self.max_bytes_per_flight <= self.max_total_bytes:
                return
            try:
                flights[n].unlink()
            except OSError as exc:
                self._reporter.error(f"cannot delete old flight log {flights[n].name}: {exc.strerror or exc}")
                continue
            total -= sizes[n]
            self.deleted_files += 1
            log.info("deleted old flight log %s to keep %s under %d bytes", flights[n].name, self.folder,
                     self.max_total_bytes)


# -- recordings for replay ---------------------------------------------------------------------------------------
INDEX_NAME = "recording.jsonl"
FRAMES_DIR = "frames"
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]


class RecordingError(Exception):
    """A recording folder that cannot be created, or read back."""


def _telemetry_json(telemetry: Telemetry) -> dict:
    out = dataclasses.asdict(telemetry)
    if math.isinf(out["range_age_s"]):
        out["range_age_s"] = None           # plain JSON has no infinity
    return out


def _telemetry_from_json(data: dict) -> Telemetry:
    """ValueError or TypeError for a field of the wrong shape, so that the entry is skipped, not replayed."""
    known = {f.name for f in dataclasses.fields(Telemetry)}
    values = {k: v for k, v in data.items() if k in known}
    for key in ("p_local", "v_local"):
        if values.get(key) is not None:
            values[key] = tuple(float(v) for v in values[key])
            if len(values[key]) != 3:
                raise ValueError(f"{key}: {len(values[key])} components, not 3")
    if "range_age_s" in values and values["range_age_s"] is None:
        values["range_age_s"] = math.inf
    for key in ("roll", "pitch", "yaw", "range_age_s", "range_m", "range_min_m", "alt_above_home_m"):
        if values.get(key) is not None:
            values[key] = float(values[key])
    if "landed_state" in values:
        values["landed_state"] = int(values["landed_state"])
    if "mode" in values:
        values["mode"] = str(values["mode"])
    if "armed" in values:
        values["armed"] = bool(values["armed"])
    return Telemetry(**values)


class Recorder:
    """Writes frames and their telemetry for replay, up to max_bytes; see the module docstring.

    Raises RecordingError only when constructed (the folder cannot be made, or already holds a
    recording): that is before the flight. Writes afterwards count their errors."""

    def __init__(self, folder: str | Path, max_bytes: int = 2_000_000_000):
        self.folder = Path(folder)
        self.max_bytes = max_bytes
        self.frames_written = 0
        self.frames_dropped = 0             # past the cap
        self.truncated = False
        self.bytes_written = 0
        self._reporter = _Reporter(f"recording in {self.folder}")
        self._end_line = (json.dumps({"truncated": True, "max_bytes": max_bytes}) + "\n").encode()
        try:
            (self.folder / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
            self._index = open(self.folder / INDEX_NAME, "xb")
        except FileExistsError:
            raise RecordingError(f"{self.folder} already holds a recording: choose another folder") from None
        except OSError as exc:
            raise RecordingError(f"cannot record in {self.folder}: {exc.strerror or exc}") from None

    @property
    def errors(self) -> int:
        return self._reporter.errors

    def write(self, frame: Frame, telemetry: Telemetry) -> None:
        if self.truncated:
            self.frames_dropped += 1
            return
        if self._index is None:
            self._reporter.lost("the recording is closed")
            return
        try:
            ok, png = cv2.imencode(".png", frame.image, _PNG_PARAMS)
        except cv2.error:
            ok = False
        if not ok:
            self._reporter.error(f"cannot encode frame {frame.seq}")
            return
        name = f"{FRAMES_DIR}/{self.frames_written:08d}.png"
        line = (json.dumps({"seq": frame.seq, "t": frame.t, "t_source": frame.t_source, "image": name,
                            "telemetry": _telemetry_json(telemetry)}) + "\n").encode()
        if self.bytes_written + png.size + len(line) + len(self._end_line) > self.max_bytes:
            self.truncated = True
            self.frames_dropped += 1
            if self._put(self._end_line):
                log.warning("recording in %s reached its cap of %d bytes: no more frames", self.folder, self.max_bytes)
            self.close()
            return
        try:
            (self.folder / name).write_bytes(png.tobytes())
        except OSError as exc:
            self._reporter.error(f"cannot write {name}: {exc.strerror or exc}")
            return
        self.bytes_written += png.size
        if self._put(line):
            self.frames_written += 1

    def close(self) -> None:
        if self._index is None:
            return
        index, self._index = self._index, None
        try:
            index.close()
        except OSError as exc:
            self._reporter.error(f"cannot close {INDEX_NAME}: {exc.strerror or exc}")

    def _put(self, data: bytes) -> bool:
        try:
            self._index.write(data)
            self._index.flush()
        except OSError as exc:
            self._reporter.error(f"cannot write {INDEX_NAME}: {exc.strerror or exc}")
            return False
        self.bytes_written += len(data)
        return True


class BackgroundRecorder:
    """A Recorder fed from the flight loop, encoding and writing in a thread of its own: a PNG of a VGA
    frame takes milliseconds, which the loop cannot spend at 60 Hz. Frames that find the queue full are
    dropped, counted in `frames_skipped`: the recording thins out, the flight does not slow down."""

    def __init__(self, recorder: Recorder, queue_frames: int = 8):
        self.recorder = recorder
        self.frames_skipped = 0
        self._queue: queue.Queue = queue.Queue(maxsize=queue_frames)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def write(self, frame: Frame, telemetry: Telemetry) -> None:
        try:
            self._queue.put_nowait((frame, telemetry))
        except queue.Full:
            self.frames_skipped += 1

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, then close the recording."""
        self._queue.put((None, None))
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            frame, telemetry = self._queue.get()
            if frame is None:
                self.recorder.close()
                return
            self.recorder.write(frame, telemetry)


def read_recording(folder: str | Path,
                   on_skip: Callable[[int, str], None] | None = None) -> Iterator[tuple[float, Frame, Telemetry]]:
    """(t, frame, telemetry) in recorded order. RecordingError (at the first item) if folder is not a recording.

    Entries that cannot be read (a line cut short by a crash, a missing image) are skipped: each is passed to
    on_skip as (line number from 1, reason) if given, else they are counted in one warning at the end."""
    folder = Path(folder)
    index = folder / INDEX_NAME
    if not folder.is_dir():
        raise RecordingError(f"{folder} is not a recording: no such folder")
    if not index.is_file():
        raise RecordingError(f"{folder} is not a recording: no {INDEX_NAME} in it")
    skipped = 0
    with open(index, "rb") as lines:
        for number, line in enumerate(lines, 1):
            try:
                entry = json.loads(line)
                if entry.get("truncated"):
                    continue
                image = cv2.imread(str(folder / entry["image"]), cv2.IMREAD_COLOR)
                if image is None:
                    raise ValueError(f"cannot read {entry['image']}")
                frame = Frame(int(entry["seq"]), float(entry["t"]), image, str(entry["t_source"]))
                telemetry = _telemetry_from_json(entry["telemetry"])
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                skipped += 1
                if on_skip is not None:
                    on_skip(number, f"missing {exc}" if isinstance(exc, KeyError) else str(exc))
                continue
            yield frame.t, frame, telemetry
    if skipped and on_skip is None:
        log.warning("recording %s: %d unreadable entries skipped", folder, skipped)
