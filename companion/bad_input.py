"""Bad input from outside (the link, the frame stream): counted by kind, and logged one clear line per kind.

The first of each kind is logged at once, with what was wrong; after that at most one line per kind every
`period_s` (wall clock) says how many more came, so that a flood of garbage cannot flood the log or the
journal. The counts live in the caller's counters object (a dataclass of ints), which tests and reports read.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping

REPORT_PERIOD_S = 10.0


class BadInputLog:
    def __init__(self, logger: logging.Logger, where: str, counters: object, kinds: Mapping[str, str],
                 period_s: float = REPORT_PERIOD_S, clock: Callable[[], float] = time.monotonic):
        """kinds: counter name -> what it is, as a phrase ("an unsigned message refused")."""
        self.logger, self.where, self.counters, self.kinds = logger, where, counters, kinds
        self.period_s, self.clock = period_s, clock
        self._logged_at: dict[str, float] = {}
        self._unreported: dict[str, int] = {}

    def note(self, kind: str, detail: str = "", n: int = 1) -> None:
        setattr(self.counters, kind, getattr(self.counters, kind) + n)
        now = self.clock()
        last = self._logged_at.get(kind)
        if last is None:
            self._logged_at[kind], self._unreported[kind] = now, 0
            self.logger.warning("%s: %s%s", self.where, self.kinds[kind], f" ({detail})" if detail else "")
            return
        self._unreported[kind] += n
        if now - last >= self.period_s:
            self.logger.warning("%s: %s: %d more in the last %.0f s (%d in all)%s", self.where, self.kinds[kind],
                                self._unreported[kind], now - last, getattr(self.counters, kind),
                                f"; latest: {detail}" if detail else "")
            self._logged_at[kind], self._unreported[kind] = now, 0
