"""Camera sources for the asyncio shell: the simulator's frame stream, or a real camera through OpenCV.

Sources (`parse_camera_source`): ``sim:HOST:PORT`` (or ``sim`` for the default
endpoint) is the simulator's TCP frame stream; a device index (``0``) or
``/dev/videoN``; a video file or an image-sequence pattern (``frames/%04d.png``);
an ``rtsp://``, ``http://`` or ``https://`` URL (e.g. MJPEG); ``gst:PIPELINE``,
a GStreamer pipeline ending in appsink, if this OpenCV was built with GStreamer.

Time (DESIGN.md "Time"): every `Frame.t` is on the autopilot's timeline.
A simulator frame carries its simulated capture time, which is that timeline,
so it needs no clock. A real camera's frame is stamped on arrival with the
clock the caller injects (in production the link's `autopilot_time`), minus
the configured exposure-to-arrival `latency_s`. The stamp is taken on the event
loop, and the wall-clock time between the grab and the stamp (the loop may be
busy with a pipeline step) is subtracted: real cameras fly with real
autopilots, whose timeline runs at wall-clock rate.

Only the newest frame is kept: a frame replaced before anyone took it is
counted in `dropped`. Grabbing never blocks the event loop: the frame stream
is read with asyncio streams; an OpenCV source is read by a thread that owns
its VideoCapture (rather than `asyncio.to_thread` per read, so that stopping
never releases a capture while another thread is inside `read`). After an
error the source is reconnected or reopened, counted in `reconnects`: at once if it had been
delivering frames, else after reconnect_s, doubling after each failure; the end of a video file is
the end of the source (`finished`).
A file is played at its own frame rate, as a camera would deliver it.

The simulator's wire format is read here from its documentation (the
companion never imports the simulator), version 1, little-endian:
magic b"MPLF", version u16, header_len u16, seq u32, t_sim_us u64, width u16,
height u16, channels u8 (3 = BGR, 1 = grey), encoding u8 (0 = raw), payload_len
u32; then header_len - 30 bytes of later fields to skip, then the payload.
"""
from __future__ import annotations

import asyncio
import logging
import math
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from companion import frame_protocol
from companion.bad_input import BadInputLog

log = logging.getLogger(__name__)

DEFAULT_SOURCE = f"sim:{frame_protocol.DEFAULT_HOST}:{frame_protocol.DEFAULT_PORT}"

# CameraSpec.kind
SIM, DEVICE, FILE, URL, GSTREAMER = "sim", "device", "file", "url", "gstreamer"
# Frame.t_source: how a frame's t was obtained.
T_SIM = "sim"               # the simulator's capture time
T_ARRIVAL = "arrival"       # the injected clock at arrival, minus latency_s

_FORMS = ("sim:HOST:PORT (the simulator's frame stream; sim alone is sim:127.0.0.1:5600), "
          "a device index such as 0, /dev/videoN, a video file or an image-sequence pattern such as "
          "frames/%04d.png, rtsp://..., http(s)://..., or gst:PIPELINE (a GStreamer pipeline ending in appsink)")
_URL_SCHEMES = ("rtsp", "rtsps", "http", "https")
_V4L_DEVICE = re.compile(r"/dev/video\d+")

_BACKOFF_MAX_FACTOR = 8         # the reconnect delay doubles after each failure, up to this times reconnect_s
_CONNECT_TIMEOUT_S = 2.0        # one TCP connect attempt to the simulator (wall clock)
# The stream reader's buffer: about one VGA frame. Much more would let stale frames queue up in this
# process; the simulator drops frames for a reader that falls behind, which keeps what we get fresh.
_STREAM_LIMIT_BYTES = 1 << 20

_MAX_PAYLOAD_BYTES = 64 << 20   # a 4K BGR frame is 25 MB: a larger payload_len is a corrupt header
_SEQ_MOD = 1 << 32


class CameraError(Exception):
    """A camera source that cannot be parsed, opened or read."""


@dataclass(frozen=True)
class CameraSpec:
    """A parsed camera source. target is what OpenCV opens: a device index or path, a file, URL or pipeline."""

    kind: str
    target: int | str | None = None
    host: str | None = None     # sim
    port: int | None = None     # sim

    def __str__(self) -> str:
        if self.kind == SIM:
            return f"sim:{self.host}:{self.port}"
        if self.kind == GSTREAMER:
            return f"gst:{self.target}"
        return str(self.target)


def _next_delay(delay: float, reconnect_s: float) -> float:
    """The wait after a failed reconnect: doubled from at least reconnect_s, at most _BACKOFF_MAX_FACTOR times it."""
    return min(max(2 * delay, reconnect_s), _BACKOFF_MAX_FACTOR * reconnect_s)


@dataclass(frozen=True)
class CameraSourceConfig:
    source: str = DEFAULT_SOURCE
    width: int = 640            # asked of a device, px
    height: int = 480
    fps: float = 60.0           # asked of a device; also the pace of a file that does not say its rate
    latency_s: float = 0.0      # exposure to arrival, taken off a real camera's arrival stamp
    reconnect_s: float = 1.0    # first wait before reconnecting after an error (wall clock)

    def __post_init__(self) -> None:
        if not isinstance(self.source, str):
            raise ValueError(f"source: must be a string, got {self.source!r}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name}: must be a positive integer, got {value!r}")
        if not self.fps > 0 or not math.isfinite(self.fps):
            raise ValueError(f"fps: must be a positive number, got {self.fps!r}")
        if not 0 <= self.latency_s < math.inf:
            raise ValueError(f"latency_s: must be >= 0, got {self.latency_s!r}")
        if not 0 < self.reconnect_s < math.inf:
            raise ValueError(f"reconnect_s: must be > 0, got {self.reconnect_s!r}")


@dataclass(frozen=True, eq=False)
class Frame:
    seq: int                    # the simulator's frame counter (wraps at 2**32), or ours for other sources
    t: float                    # capture time on the autopilot's timeline, s
    image: np.ndarray           # H x W x 3 BGR uint8; read-only for simulator frames
    t_source: str               # T_SIM or T_ARRIVAL
    arrived_mono: float | None = None   # time.monotonic() when it was taken in (None: not from a live source)


# -- parsing -----------------------------------------------------------------------------------------
def opencv_has_gstreamer() -> bool:
    return re.search(r"GStreamer:\s*YES", cv2.getBuildInformation()) is not None


def parse_camera_source(text: str = DEFAULT_SOURCE) -> CameraSpec:
    """A --camera string as a CameraSpec; CameraError naming the accepted forms if it is not one."""
    def bad(reason: str) -> CameraError:
        return CameraError(f"bad camera source {text!r} ({reason}): expected {_FORMS}")

    stripped = text.strip()
    if not stripped:
        raise bad("empty")
    prefix, colon, rest = stripped.partition(":")
    scheme = prefix.lower()
    if scheme == SIM and not colon:
        return CameraSpec(SIM, host=frame_protocol.DEFAULT_HOST, port=frame_protocol.DEFAULT_PORT)
    if scheme == SIM:
        host, _, port = rest.rpartition(":")
        if not host or any(c.isspace() or c == ":" for c in host):
            raise bad("HOST must be a name or an IPv4 address")
        if not port.isdecimal() or not 1 <= int(port) <= 65535:
            raise bad("port must be 1..65535")
        return CameraSpec(SIM, host=host, port=int(port))
    if scheme == "gst" and colon:
        pipeline = rest.strip()
        if not pipeline:
            raise bad("empty pipeline")
        if not opencv_has_gstreamer():
            raise CameraError(f"camera source {text!r} needs OpenCV built with GStreamer, and this OpenCV "
                              f"{cv2.__version__} has none: use another form ({_FORMS})")
        if "appsink" not in pipeline:
            raise bad("the pipeline must end in appsink, where OpenCV takes the frames")
        return CameraSpec(GSTREAMER, target=pipeline)
    if scheme in _URL_SCHEMES and rest.startswith("//"):
        if len(rest) <= 2:
            raise bad("no host in the URL")
        return CameraSpec(URL, target=stripped)
    if stripped.isdecimal():
        return CameraSpec(DEVICE, target=int(stripped))
    if _V4L_DEVICE.fullmatch(stripped):
        return CameraSpec(DEVICE, target=stripped)
    if "://" in stripped:
        raise bad(f"unknown URL scheme {prefix!r}")
    path = Path(stripped).expanduser()
    if "%" in path.name:            # an image sequence: OpenCV finds the numbered files itself
        if not path.parent.is_dir():
            raise bad(f"no folder {str(path.parent)!r} for the image sequence")
        return CameraSpec(FILE, target=str(path))
    if not path.is_file():
        raise bad("no such file")
    return CameraSpec(FILE, target=str(path))


# -- the simulator's frame stream ---------------------------------------------------------------------
def _decode_header(data: bytes) -> frame_protocol.FrameHeader:
    """The version-1 fields; CameraError when the bytes are not a frame header (out of sync)."""
    try:
        h = frame_protocol.decode_header(data)
    except frame_protocol.FrameStreamError as exc:
        raise CameraError(str(exc)) from None
    if h.payload_len > _MAX_PAYLOAD_BYTES:
        raise CameraError(f"payload_len {h.payload_len} is implausible: corrupt header")
    return h


def _unusable(h: frame_protocol.FrameHeader) -> str | None:
    """Why a well-framed frame cannot be shown (the stream stays in sync: its payload is skipped)."""
    if h.encoding != frame_protocol.ENCODING_RAW_U8:
        return f"frame {h.seq}: unsupported encoding {h.encoding}"
    if h.channels not in (1, 3):
        return f"frame {h.seq}: {h.channels} channels, expected 3 (BGR) or 1 (grey)"
    if h.width == 0 or h.height == 0 or h.payload_len != h.width * h.height * h.channels:
        return f"frame {h.seq}: payload_len {h.payload_len} does not match {h.width}x{h.height}x{h.channels}"
    return None


def _to_bgr(image: np.ndarray) -> np.ndarray | None:
    """A BGR uint8 image, or None if it cannot be one."""
    if image is None or image.dtype != np.uint8 or image.size == 0:
        return None
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return None


# -- the reader ------------------------------------------------------------------------------------------
class CameraReader:
    """Keeps the newest frame of one camera source; see the module docstring.

    Counters (live, changed only on the event loop): received (frames taken in from the source), dropped
    (replaced before anyone took them), skipped (simulator frames we never got: seq gaps), bad_frames
    (unusable frames), errors (failed connects, opens and reads), reconnects (successful ones after an
    error), unstamped (real-camera frames the clock could not stamp yet: dropped).
    """

    def __init__(self, config: CameraSourceConfig | None = None, clock: Callable[[], float] | None = None):
        self.config = config = config or CameraSourceConfig()
        self.spec = parse_camera_source(config.source)
        if self.spec.kind != SIM and clock is None:
            raise CameraError(f"camera {self.spec} stamps frames on arrival and needs a clock "
                              "(the link's autopilot_time)")
        self._clock = clock
        self.received = self.dropped = self.skipped = self.bad_frames = 0
        self.errors = self.reconnects = self.unstamped = 0
        self.last_error: str | None = None
        self._bad_input = BadInputLog(log, f"camera {self.spec}", self, {"bad_frames": "an unusable frame dropped"})
        self.finished = False                   # a file source played to its end
        self._latest: Frame | None = None
        self._latest_taken = False
        self._arrived_t: float | None = None    # the newest frame's arrival, on the autopilot's timeline
        self._changed = asyncio.Event()         # replaced by a fresh one at every change
        self._next_seq = 0
        self._task: asyncio.Task | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()

    # -- life cycle ----------------------------------------------------------------------------------------
    async def start(self, timeout_s: float = 5.0) -> None:
        """Open the source, retrying with backoff for up to timeout_s (wall clock; a file is tried once);
        CameraError with the last reason if it cannot be opened."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        delay = self.config.reconnect_s
        while True:
            try:
                if self.spec.kind == SIM:
                    streams = await self._connect_sim()
                else:
                    capture = await asyncio.to_thread(self._open_capture)
                break
            except CameraError:
                if self.spec.kind == FILE or loop.time() + delay > deadline:
                    raise
                await asyncio.sleep(delay)
                delay = _next_delay(delay, self.config.reconnect_s)
        if self.spec.kind == SIM:
            self._task = asyncio.create_task(self._run_sim(streams), name=f"camera {self.spec}")
        else:
            self._thread = threading.Thread(target=self._run_capture, args=(capture, loop), daemon=True,
                                            name=f"camera {self.spec}")
            self._thread.start()

    def stop(self) -> None:
        """Stop reading; does not wait (a capture thread releases its camera after its current read)."""
        self._stopping.set()
        if self._task is not None:
            self._task.cancel()
        if self._writer is not None:
            self._writer.close()

    # -- frames -------------------------------------------------------------------------------------------
    def latest(self) -> Frame | None:
        """The newest frame, or None before the first."""
        if self._latest is not None:
            self._latest_taken = True
        return self._latest

    async def next_frame(self, after_seq: int | None = None, timeout_s: float = 1.0) -> Frame | None:
        """The newest frame once it is not the one numbered after_seq (any frame if None); None after
        timeout_s (wall clock) or when a finished source has nothing newer. A seq that differs counts as
        newer, so a simulator that restarts its count is followed."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            frame = self._latest
            if frame is not None and frame.seq != after_seq:
                self._latest_taken = True
                return frame
            remaining = deadline - loop.time()
            if self.finished or remaining <= 0:
                return None
            try:
                await asyncio.wait_for(self._changed.wait(), remaining)
            except TimeoutError:
                return None

    def frozen_for_s(self, now: float) -> float:
        """Time since the newest frame arrived, now on the autopilot's timeline; inf before the first.
        A simulator frame's arrival is taken as its capture time (the transport is local and fast)."""
        if self._arrived_t is None:
            return math.inf
        return max(0.0, now - self._arrived_t)

    def _publish(self, frame: Frame, arrived_t: float) -> None:
        if self._latest is not None and not self._latest_taken:
            self.dropped += 1
        self._latest, self._latest_taken, self._arrived_t = frame, False, arrived_t
        self._notify()

    def _notify(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()

    def _error(self, reason: str) -> None:
        self.errors += 1
        self.last_error = reason
        log.warning("camera %s: %s", self.spec, reason)

    def _bad_frame(self, reason: str) -> None:
        self.last_error = reason
        self._bad_input.note("bad_frames", reason)

    # -- the simulator's stream -------------------------------------------------------------------------------
    async def _connect_sim(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        try:
            streams = await asyncio.wait_for(self._open_sim_stream(), _CONNECT_TIMEOUT_S)
        except TimeoutError:
            raise CameraError(f"cannot connect to camera {self.spec}: no answer in {_CONNECT_TIMEOUT_S} s") from None
        except OSError as exc:
            raise CameraError(f"cannot connect to camera {self.spec}: {exc.strerror or exc}") from None
        self._writer = streams[1]
        return streams

    async def _open_sim_stream(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        # A receive buffer of about one frame, set before connecting so that the window is small from the
        # start: the kernel's autotuned buffers would hold several frames, which then reach us stale.
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _STREAM_LIMIT_BYTES)
            sock.setblocking(False)
            await asyncio.get_running_loop().sock_connect(sock, (self.spec.host, self.spec.port))
        except BaseException:
            sock.close()
            raise
        return await asyncio.open_connection(sock=sock, limit=_STREAM_LIMIT_BYTES)

    async def _run_sim(self, streams: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None) -> None:
        delay = self.config.reconnect_s
        while True:
            if streams is None:
                await asyncio.sleep(delay)
                try:
                    streams = await self._connect_sim()
                except CameraError as exc:
                    self._error(str(exc))
                    delay = _next_delay(delay, self.config.reconnect_s)
                    continue
                self.reconnects += 1
            reader, writer = streams
            received = self.received
            try:
                await self._read_sim(reader)
            except asyncio.IncompleteReadError:
                self._error("the simulator closed the frame stream")
            except (OSError, CameraError) as exc:
                self._error(f"frame stream: {exc}")
            finally:
                writer.close()
                streams = None
            # A stream that delivered frames and broke (the other end restarted, a hiccup): reconnect at once, so
            # a flight loses a few frames rather than the reconnect_s that would start a re-localization. A
            # failed attempt then backs off from reconnect_s.
            delay = 0.0 if self.received > received else self.config.reconnect_s

    async def _read_sim(self, reader: asyncio.StreamReader) -> None:
        """Frames until the stream fails (an exception: EOF, a socket error, or bytes out of sync)."""
        prev_seq = None
        while True:
            h = _decode_header(await reader.readexactly(frame_protocol.HEADER_LEN))
            await reader.readexactly(h.header_len - frame_protocol.HEADER_LEN)
            payload = await reader.readexactly(h.payload_len)
            problem = _unusable(h)
            if problem is not None:
                self._bad_frame(problem)
                continue
            image = np.frombuffer(payload, np.uint8).reshape(h.height, h.width, h.channels)
            if h.channels == 1:
                image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            self.received += 1
            if prev_seq is not None:
                gap = (h.seq - prev_seq - 1) % _SEQ_MOD
                if gap < _SEQ_MOD // 2:         # a count that went back is a restart, not a gap
                    self.skipped += gap
            prev_seq = h.seq
            t = h.t_sim_us / 1e6
            self._publish(Frame(h.seq, t, image, T_SIM, time.monotonic()), arrived_t=t)

    # -- OpenCV sources -------------------------------------------------------------------------------------------
    def _open_capture(self) -> cv2.VideoCapture:
        """Blocking (an RTSP open can take seconds): run it off the event loop."""
        api = cv2.CAP_GSTREAMER if self.spec.kind == GSTREAMER else cv2.CAP_ANY
        try:
            capture = cv2.VideoCapture(self.spec.target, api)
        except cv2.error as exc:
            raise CameraError(f"cannot open camera {self.spec}: {exc}") from None
        if not capture.isOpened():
            capture.release()
            raise CameraError(f"cannot open camera {self.spec}: OpenCV could not open it")
        if self.spec.kind == DEVICE:
            c = self.config
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, c.width)
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height)
            capture.set(cv2.CAP_PROP_FPS, c.fps)
            # The driver's default queue of several buffers would hand out frames that are already old.
            capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            log.info("camera %s: %dx%d at %.0f fps (asked %dx%d at %.0f)", self.spec,
                     capture.get(cv2.CAP_PROP_FRAME_WIDTH), capture.get(cv2.CAP_PROP_FRAME_HEIGHT),
                     capture.get(cv2.CAP_PROP_FPS), c.width, c.height, c.fps)
        return capture

    def _file_period_s(self, capture: cv2.VideoCapture) -> float:
        fps = capture.get(cv2.CAP_PROP_FPS)
        return 1.0 / (fps if math.isfinite(fps) and fps > 0 else self.config.fps)

    def _run_capture(self, capture: cv2.VideoCapture | None, loop: asyncio.AbstractEventLoop) -> None:
        """The capture thread: grabs frames and hands them to the loop; all bookkeeping happens there."""
        def post(callback, *args) -> bool:
            try:
                loop.call_soon_threadsafe(callback, *args)
                return True
            except RuntimeError:        # the loop is closed: nobody is listening any more
                return False

        is_file = self.spec.kind == FILE
        period_s = self._file_period_s(capture) if is_file else 0.0
        due = time.monotonic()
        delay = self.config.reconnect_s
        streamed = False                  # frames since the capture was (re)opened
        try:
            while not self._stopping.is_set():
                if capture is None:
                    if self._stopping.wait(delay):
                        break
                    try:
                        capture = self._open_capture()
                    except CameraError as exc:
                        delay = _next_delay(delay, self.config.reconnect_s)
                        if not post(self._error, str(exc)):
                            break
                        continue
                    delay = self.config.reconnect_s
                    streamed = False
                    if not post(self._reopened):
                        break
                try:
                    ok, image = capture.read()
                except cv2.error as exc:
                    ok, image = False, None
                    log.debug("camera %s: %s", self.spec, exc)
                grabbed_mono = time.monotonic()
                if not ok and is_file:
                    post(self._finish)
                    break
                if not ok:
                    capture.release()
                    capture = None
                    # As the frame stream does (_run_sim): a camera that was delivering is reopened at once.
                    delay = 0.0 if streamed else self.config.reconnect_s
                    if not post(self._error, "read failed: reopening the camera"):
                        break
                    continue
                bgr = _to_bgr(image)
                delivered = (post(self._deliver, bgr, grabbed_mono) if bgr is not None else
                             post(self._bad_frame, f"unusable image {image.dtype} {image.shape}"))
                if not delivered:
                    break
                streamed |= bgr is not None
                if is_file:             # play at the file's rate, on a schedule so the rate does not drift
                    due += period_s
                    if self._stopping.wait(max(0.0, due - time.monotonic())):
                        break
        finally:
            if capture is not None:
                capture.release()

    def _reopened(self) -> None:
        self.reconnects += 1

    def _finish(self) -> None:
        self.finished = True
        self._notify()

    def _deliver(self, image: np.ndarray, grabbed_mono: float) -> None:
        self.received += 1
        try:
            now = self._clock()
        except Exception:               # e.g. the link's clock before its first timestamped message
            self.unstamped += 1
            return
        arrived_t = now - (time.monotonic() - grabbed_mono)
        frame = Frame(self._next_seq, arrived_t - self.config.latency_s, image, T_ARRIVAL, grabbed_mono)
        self._next_seq += 1
        self._publish(frame, arrived_t)
