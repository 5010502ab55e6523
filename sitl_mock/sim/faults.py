"""Injected faults: what goes wrong on the MAVLink link and in the camera, as scenario keys (`faults:`).

Pure and seeded: each model takes simulated time and decides, from its own random generator, what happens
to the next message or frame; the wire (sitl_mock/wire/faulty_link.py, runner.py) carries it out. Windows
are flat lists of (start, duration) pairs in simulated seconds, e.g. `outages: [30, 5, 80, 2]`.

The link: messages lost at random (`loss_pct`) and in bursts (a burst starts on average every
`burst_every_s`, exponential, and lasts `burst_s`), delayed by `delay_s` plus up to `jitter_s` (in order,
as a stream keeps it), the link dead both ways during `outages` (a radio out of range: the connection
stays, nothing passes) and `garbage_hz` bursts of `garbage_bytes` random bytes in what the autopilot sends.
Loss and delay apply from `start_s` to `end_s`.

The camera: frames dropped at random (`drop_pct`), and windows of frozen frames (the last image again,
with new stamps), black frames, over-exposed frames (`overexposure_gain` times brighter, clipped) and
`disconnects` (every consumer of the frame stream dropped at that time; they reconnect).
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

import numpy as np


def _windows(name: str, flat: tuple[float, ...]) -> tuple[tuple[float, float], ...]:
    if len(flat) % 2 or any(not math.isfinite(v) for v in flat) or any(d < 0 for d in flat[1::2]):
        raise ValueError(f"{name}: expected [start, duration, ...] pairs of seconds, duration >= 0, got {list(flat)}")
    return tuple(zip(flat[::2], flat[1::2]))


def _inside(windows: tuple[tuple[float, float], ...], t: float) -> bool:
    return any(start <= t < start + duration for start, duration in windows)


def _percent(name: str, value: float) -> None:
    if not 0.0 <= value <= 100.0:
        raise ValueError(f"{name}: must be 0..100 %, got {value}")


@dataclass(frozen=True)
class LinkFaults:
    loss_pct: float = 0.0
    burst_every_s: float = 0.0                # 0: no bursts
    burst_s: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    outages: tuple[float, ...] = ()           # [start, duration, ...]
    garbage_hz: float = 0.0
    garbage_bytes: int = 32
    start_s: float = 0.0
    end_s: float = math.inf

    def __post_init__(self) -> None:
        _percent("loss_pct", self.loss_pct)
        _windows("outages", self.outages)
        for name in ("burst_every_s", "burst_s", "delay_s", "jitter_s", "garbage_hz"):
            if not 0.0 <= getattr(self, name) < math.inf:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.burst_every_s and not self.burst_s:
            raise ValueError("burst_s: must be > 0 when burst_every_s is set")
        if not 1 <= self.garbage_bytes <= 4096:
            raise ValueError(f"garbage_bytes: must be 1..4096, got {self.garbage_bytes}")
        if not self.start_s <= self.end_s:
            raise ValueError(f"end_s: must not be before start_s ({self.start_s}), got {self.end_s}")

    @property
    def active(self) -> bool:
        return self != LinkFaults()


@dataclass(frozen=True)
class CameraFaults:
    drop_pct: float = 0.0
    frozen: tuple[float, ...] = ()            # [start, duration, ...]
    black: tuple[float, ...] = ()
    overexposed: tuple[float, ...] = ()
    overexposure_gain: float = 4.0
    disconnects: tuple[float, ...] = ()       # times

    def __post_init__(self) -> None:
        _percent("drop_pct", self.drop_pct)
        for name in ("frozen", "black", "overexposed"):
            _windows(name, getattr(self, name))
        if not 1.0 <= self.overexposure_gain < math.inf:
            raise ValueError(f"overexposure_gain: must be >= 1, got {self.overexposure_gain}")

    @property
    def active(self) -> bool:
        return self != CameraFaults()


@dataclass(frozen=True)
class Faults:
    link: LinkFaults = field(default_factory=LinkFaults)
    camera: CameraFaults = field(default_factory=CameraFaults)


class LinkFaultModel:
    """The link's faults over simulated time. Counters: lost (messages), garbage_sent (bytes)."""

    def __init__(self, faults: LinkFaults, seed: int):
        self.faults = faults
        self._rng = random.Random(f"link-faults-{seed}")
        self._outages = _windows("outages", faults.outages)
        self._burst_end = -math.inf
        self._next_burst = self._draw_burst_gap(faults.start_s)
        self._next_garbage = faults.start_s
        self.lost = 0
        self.garbage_sent = 0

    def _draw_burst_gap(self, t: float) -> float:
        every = self.faults.burst_every_s
        return t + self._rng.expovariate(1.0 / every) if every > 0 else math.inf

    def _in_span(self, t: float) -> bool:
        return self.faults.start_s <= t < self.faults.end_s

    def dead(self, t: float) -> bool:
        """An outage: nothing passes, either way."""
        return _inside(self._outages, t)

    def lose(self, t: float) -> bool:
        """Is the next message (either way) lost? Decided once per message."""
        f = self.faults
        lost = self.dead(t)
        if not lost and self._in_span(t):
            while t >= self._next_burst:                # bursts start and end on their own clock
                self._burst_end = self._next_burst + f.burst_s
                self._next_burst = self._draw_burst_gap(self._burst_end)
            lost = t < self._burst_end or (f.loss_pct > 0 and self._rng.random() * 100.0 < f.loss_pct)
        self.lost += lost
        return lost

    def delay_s(self, t: float) -> float:
        f = self.faults
        if not self._in_span(t) or (f.delay_s == 0 and f.jitter_s == 0):
            return 0.0
        return f.delay_s + self._rng.uniform(0.0, f.jitter_s)

    def garbage(self, t: float) -> bytes:
        """Random bytes due by t (empty if none), to go out between messages."""
        f = self.faults
        if f.garbage_hz <= 0 or not self._in_span(t) or t < self._next_garbage or self.dead(t):
            return b""
        self._next_garbage = max(self._next_garbage + 1.0 / f.garbage_hz, t)
        data = self._rng.randbytes(f.garbage_bytes)
        self.garbage_sent += len(data)
        return data


class CameraFaultModel:
    """The camera's faults over simulated time. Counters: dropped, frozen, black, overexposed (frames)."""

    def __init__(self, faults: CameraFaults, seed: int):
        self.faults = faults
        self._rng = random.Random(f"camera-faults-{seed}")
        self._frozen = _windows("frozen", faults.frozen)
        self._black = _windows("black", faults.black)
        self._overexposed = _windows("overexposed", faults.overexposed)
        self._disconnects = sorted(faults.disconnects)
        self._last: np.ndarray | None = None
        self.dropped = self.frozen = self.black = self.overexposed = 0

    def frame(self, t: float, image: np.ndarray) -> np.ndarray | None:
        """The image to send for a frame captured at t, or None if it is lost."""
        f = self.faults
        if _inside(self._frozen, t) and self._last is not None:
            self.frozen += 1
            return self._last
        if f.drop_pct > 0 and self._rng.random() * 100.0 < f.drop_pct:
            self.dropped += 1
            return None
        if _inside(self._black, t):
            self.black += 1
            image = np.zeros_like(image)
        elif _inside(self._overexposed, t):
            self.overexposed += 1
            image = np.clip(image.astype(np.float32) * f.overexposure_gain, 0, 255).astype(np.uint8)
        self._last = image
        return image

    def disconnect_due(self, t: float) -> bool:
        """True once for each disconnect time reached."""
        if self._disconnects and t >= self._disconnects[0]:
            self._disconnects.pop(0)
            return True
        return False
