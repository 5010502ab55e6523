"""The autopilot's clock as a function of the local monotonic clock (DESIGN.md "Time"). Pure."""
from __future__ import annotations

import math
from collections import deque

import numpy as np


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

