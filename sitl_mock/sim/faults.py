"""Injected faults: what goes wrong on the MAVLink link, in the camera, in the sensors and in the air, as
scenario keys (`faults:`).

Pure and seeded: each model takes simulated time and decides, from its own random generator, what happens
to the next message, frame or sensor reading; the wire (sitl_mock/wire/faulty_link.py, runner.py) carries
out the link's and the camera's, the world (sitl_mock/sim/world.py, sensors.py) the sensors' and the air's,
so these act in the lockstep harness as well as over the wire. Windows are flat lists of (start, duration)
pairs in simulated seconds, e.g. `outages: [30, 5, 80, 2]`.

The link: messages lost at random (`loss_pct`) and in bursts (a burst starts on average every
`burst_every_s`, exponential, and lasts `burst_s`), delayed by `delay_s` plus up to `jitter_s` (in order,
as a stream keeps it), the link dead both ways during `outages` (a radio out of range: the connection
stays, nothing passes) and `garbage_hz` bursts of `garbage_bytes` random bytes in what the autopilot sends.
Loss and delay apply from `start_s` to `end_s`.

The camera: frames dropped at random (`drop_pct`; during the `drops` windows only, if there are any), and windows of frozen frames (the last image again,
with new stamps), black frames, over-exposed frames (`overexposure_gain` times brighter, clipped) and
`disconnects` (every consumer of the frame stream dropped at that time; they reconnect).

The rangefinder: `dropouts` (no reading at all: ArduPilot sends no DISTANCE_SENSOR for a sensor without
data) and `spikes` windows in which `spike_pct` of the readings are off by up to `spike_m` (uniform, either
sign; a reading never goes below 0).

The estimator: `unhealthy` windows in which the EKF reports its horizontal position as not usable
(EKF_STATUS_REPORT without the POS_HORIZ flags) with variances at `variance` (1.0 and above is past
ArduCopter's FS_EKF_THRESH, 0.8 by default, so its EKF failsafe follows: sitl_mock/sim/autopilot.py), while
its position error grows at `drift_mps` in a random direction; and `glitches` (a GPS glitch the EKF
follows): during each window the local position is off by `glitch_m` towards `glitch_bearing_deg` (a jump
in at the start, a jump back at the end); and `gps_losses` (no GPS): the EKF dead-reckons, its flags and
variances unchanged, its position error growing at `drift_mps` (gone when the GPS is back), and
`dead_reckoning_s` into the loss it reports the horizontal position as not usable, its variances still low. That is what ArduCopter's SITL
did with SIM_GPS1_ENABLE 0 in a GUIDED hover (config/ardupilot/README.md): EKF_STATUS_REPORT's variances at
0.00-0.04 throughout, and "EKF variance", "EKF Failsafe: changed to LAND Mode" 8.2 s after the GPS went, its
1 s of checks included. GPS_RAW_INT says NO_FIX at once (sitl_mock.sim.sensors.gps_fix).

The battery: `sags` windows in which the pack's voltage is `sag_v` lower and the remaining capacity it
reports `sag_remaining_pct` lower (0 for a monitor that counts milliamp-hours, as ArduPilot's does with a
current sensor; a voltage-based estimate falls with the voltage).

The air: `gusts` windows of a gust of `gust_mps` from `gust_from_deg` (a bearing, as wind is named), on top
of the scenario's wind, rising and falling over `gust_rise_s` at each end.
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
    drops: tuple[float, ...] = ()             # [start, duration, ...] of drop_pct; none: always
    frozen: tuple[float, ...] = ()            # [start, duration, ...]
    black: tuple[float, ...] = ()
    overexposed: tuple[float, ...] = ()
    overexposure_gain: float = 4.0
    disconnects: tuple[float, ...] = ()       # times

    def __post_init__(self) -> None:
        _percent("drop_pct", self.drop_pct)
        for name in ("drops", "frozen", "black", "overexposed"):
            _windows(name, getattr(self, name))
        if not 1.0 <= self.overexposure_gain < math.inf:
            raise ValueError(f"overexposure_gain: must be >= 1, got {self.overexposure_gain}")

    @property
    def active(self) -> bool:
        return self != CameraFaults()


def _non_negative(name: str, value: float) -> None:
    if not 0.0 <= value < math.inf:
        raise ValueError(f"{name}: must be >= 0, got {value}")


@dataclass(frozen=True)
class RangefinderFaults:
    dropouts: tuple[float, ...] = ()          # [start, duration, ...]: no readings
    spikes: tuple[float, ...] = ()            # [start, duration, ...]: some readings off
    spike_pct: float = 20.0
    spike_m: float = 1.0

    def __post_init__(self) -> None:
        _windows("dropouts", self.dropouts)
        _windows("spikes", self.spikes)
        _percent("spike_pct", self.spike_pct)
        _non_negative("spike_m", self.spike_m)


@dataclass(frozen=True)
class EkfFaults:
    unhealthy: tuple[float, ...] = ()         # [start, duration, ...]
    variance: float = 1.5                     # EKF_STATUS_REPORT's variances while unhealthy
    drift_mps: float = 0.2                    # the position error's growth while unhealthy
    glitches: tuple[float, ...] = ()          # [start, duration, ...]: the local position off by glitch_m
    glitch_m: float = 3.0
    glitch_bearing_deg: float = 90.0          # towards east
    gps_losses: tuple[float, ...] = ()        # [start, duration, ...]: no GPS, the EKF dead-reckons
    dead_reckoning_s: float = 7.2             # into a GPS loss, the horizontal position is no longer usable

    def __post_init__(self) -> None:
        _windows("unhealthy", self.unhealthy)
        _windows("glitches", self.glitches)
        _windows("gps_losses", self.gps_losses)
        for name in ("variance", "drift_mps", "glitch_m", "dead_reckoning_s"):
            _non_negative(name, getattr(self, name))
        if not math.isfinite(self.glitch_bearing_deg):
            raise ValueError(f"glitch_bearing_deg: must be finite, got {self.glitch_bearing_deg}")


@dataclass(frozen=True)
class BatteryFaults:
    sags: tuple[float, ...] = ()              # [start, duration, ...]
    sag_v: float = 1.0
    sag_remaining_pct: float = 0.0

    def __post_init__(self) -> None:
        _windows("sags", self.sags)
        _non_negative("sag_v", self.sag_v)
        _percent("sag_remaining_pct", self.sag_remaining_pct)


@dataclass(frozen=True)
class WindFaults:
    gusts: tuple[float, ...] = ()             # [start, duration, ...]
    gust_mps: float = 3.0
    gust_from_deg: float = 0.0                # from the north
    gust_rise_s: float = 0.5

    def __post_init__(self) -> None:
        _windows("gusts", self.gusts)
        _non_negative("gust_mps", self.gust_mps)
        _non_negative("gust_rise_s", self.gust_rise_s)
        if not math.isfinite(self.gust_from_deg):
            raise ValueError(f"gust_from_deg: must be finite, got {self.gust_from_deg}")


@dataclass(frozen=True)
class Faults:
    link: LinkFaults = field(default_factory=LinkFaults)
    camera: CameraFaults = field(default_factory=CameraFaults)
    rangefinder: RangefinderFaults = field(default_factory=RangefinderFaults)
    ekf: EkfFaults = field(default_factory=EkfFaults)
    battery: BatteryFaults = field(default_factory=BatteryFaults)
    wind: WindFaults = field(default_factory=WindFaults)


class LinkFaultModel:
    """The link's faults over simulated time. Counters: lost (messages), garbage_sent (bytes).

    `origin_s` shifts every window and the loss's span, as SensorFaultModel's does.
    """

    def __init__(self, faults: LinkFaults, seed: int, origin_s: float = 0.0):
        self.faults = faults
        self.origin_s = origin_s
        self._rng = random.Random(f"link-faults-{seed}")
        self._outages = tuple((origin_s + start, d) for start, d in _windows("outages", faults.outages))
        self._start_s, self._end_s = origin_s + faults.start_s, origin_s + faults.end_s
        self._burst_end = -math.inf
        self._next_burst = self._draw_burst_gap(self._start_s)
        self._next_garbage = self._start_s
        self.lost = 0
        self.garbage_sent = 0

    def _draw_burst_gap(self, t: float) -> float:
        every = self.faults.burst_every_s
        return t + self._rng.expovariate(1.0 / every) if every > 0 else math.inf

    def _in_span(self, t: float) -> bool:
        return self._start_s <= t < self._end_s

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
    """The camera's faults over simulated time. Counters: dropped, frozen, black, overexposed (frames).

    `origin_s` shifts every window and disconnect, as SensorFaultModel's does.
    """

    def __init__(self, faults: CameraFaults, seed: int, origin_s: float = 0.0):
        self.faults = faults
        self._rng = random.Random(f"camera-faults-{seed}")

        def shifted(name: str) -> tuple[tuple[float, float], ...]:
            return tuple((origin_s + start, d) for start, d in _windows(name, getattr(faults, name)))

        self._drops, self._frozen, self._black = shifted("drops"), shifted("frozen"), shifted("black")
        self._overexposed = shifted("overexposed")
        self._disconnects = sorted(origin_s + t for t in faults.disconnects)
        self._last: np.ndarray | None = None
        self.dropped = self.frozen = self.black = self.overexposed = 0

    def frame(self, t: float, image: np.ndarray) -> np.ndarray | None:
        """The image to send for a frame captured at t, or None if it is lost."""
        f = self.faults
        if _inside(self._frozen, t) and self._last is not None:
            self.frozen += 1
            return self._last
        dropping = not self._drops or _inside(self._drops, t)
        if f.drop_pct > 0 and dropping and self._rng.random() * 100.0 < f.drop_pct:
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


class SensorFaultModel:
    """The sensors' and the air's faults over simulated time, as the world applies them (world.py, sensors.py).

    `origin_s` shifts every window: a window [start, duration] acts from origin_s + start (a campaign that
    injects a fault when the companion reaches a state moves the origin there). Counters: range_dropped,
    range_spiked (readings).
    """

    def __init__(self, faults: Faults, seed: int, origin_s: float = 0.0):
        self.rangefinder, self.ekf, self.battery, self.wind = faults.rangefinder, faults.ekf, faults.battery, faults.wind
        self.origin_s = origin_s
        self._rng = random.Random(f"sensor-faults-{seed}")
        heading = self._rng.uniform(0.0, 2.0 * math.pi)
        self._drift_dir = np.array([math.cos(heading), math.sin(heading), 0.0])
        self._drift = np.zeros(3)
        self._gps_drift = np.zeros(3)
        self.range_dropped = self.range_spiked = 0
        self._dropouts = _windows("dropouts", self.rangefinder.dropouts)
        self._spikes = _windows("spikes", self.rangefinder.spikes)
        self._unhealthy = _windows("unhealthy", self.ekf.unhealthy)
        self._glitches = _windows("glitches", self.ekf.glitches)
        self._gps_losses = _windows("gps_losses", self.ekf.gps_losses)
        self._sags = _windows("sags", self.battery.sags)
        self._gusts = _windows("gusts", self.wind.gusts)

    def _in(self, windows: tuple[tuple[float, float], ...], t: float) -> bool:
        return _inside(windows, t - self.origin_s)

    # -- the rangefinder ------------------------------------------------------------------------------
    def range_dropped_at(self, t: float) -> bool:
        dropped = self._in(self._dropouts, t)
        self.range_dropped += dropped
        return dropped

    def range_m(self, t: float, distance_m: float) -> float:
        f = self.rangefinder
        if self._in(self._spikes, t) and self._rng.random() * 100.0 < f.spike_pct:
            self.range_spiked += 1
            return max(0.0, distance_m + self._rng.uniform(-f.spike_m, f.spike_m))
        return distance_m

    # -- the estimator ----------------------------------------------------------------------------------
    def ekf_unhealthy(self, t: float) -> bool:
        return self._in(self._unhealthy, t)

    def gps_lost(self, t: float) -> bool:
        return self._in(self._gps_losses, t)

    def ekf_position_lost(self, t: float) -> bool:
        """A GPS loss longer than the EKF's dead reckoning: no usable horizontal position, variances low."""
        tau = t - self.origin_s
        return any(start + self.ekf.dead_reckoning_s <= tau < start + duration for start, duration in self._gps_losses)

    def ekf_error_m(self, t: float, dt: float) -> np.ndarray:
        """What the faults add to the EKF's position error now (NED, m); dt: since the last sample."""
        f = self.ekf
        if self.ekf_unhealthy(t):
            self._drift = self._drift + f.drift_mps * dt * self._drift_dir
        # Dead reckoning drifts too, and the GPS's return takes it back (the real SITL: a 0.23 m step, gone in 3 s).
        self._gps_drift = self._gps_drift + f.drift_mps * dt * self._drift_dir if self.gps_lost(t) \
            else np.zeros(3)
        error = self._drift + self._gps_drift
        if self._in(self._glitches, t):
            bearing = math.radians(f.glitch_bearing_deg)
            error[:2] += f.glitch_m * np.array([math.cos(bearing), math.sin(bearing)])
        return error

    # -- the battery --------------------------------------------------------------------------------------
    def battery_sag(self, t: float) -> tuple[float, float]:
        """(volts, remaining percent) taken off the battery's readings now."""
        f = self.battery
        return (f.sag_v, f.sag_remaining_pct) if self._in(self._sags, t) else (0.0, 0.0)

    # -- the air ------------------------------------------------------------------------------------------
    def gust_ne_mps(self, t: float) -> np.ndarray:
        """The gust's air velocity (north, east) now: from gust_from_deg, ramped over gust_rise_s at each end."""
        f = self.wind
        tau = t - self.origin_s
        for start, duration in self._gusts:
            if start <= tau < start + duration:
                ramp = min(tau - start, start + duration - tau)
                scale = min(1.0, ramp / f.gust_rise_s) if f.gust_rise_s > 0 else 1.0
                towards = math.radians(f.gust_from_deg) + math.pi      # wind is named by where it comes from
                return f.gust_mps * scale * np.array([math.cos(towards), math.sin(towards)])
        return np.zeros(2)
