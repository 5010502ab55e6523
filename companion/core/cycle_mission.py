"""Automated cycle missions: the operator signals of the paper's experiments (section 4.2).

Section 4.2.3 (life-long): the land signal comes 10 s after takeoff; after a
touchdown the UAV rests 1 s on the deck, then takes off again; N attempts.
Section 4.2.1 (same start): the land signal comes 30 s after tracking starts.
An attempt is one land signal; it ends in a touchdown or in a
re-localization (a failed attempt), after which the next land signal comes
`land_after_s` after tracking resumes.
"""
from __future__ import annotations

from dataclasses import dataclass

from companion.core.mission import Signal, State

REFERENCES = ("takeoff", "tracking")


@dataclass(frozen=True)
class CycleConfig:
    attempts: int = 50
    land_after_s: float = 10.0        # section 4.2.3: 10 s; section 4.2.1: 30 s
    land_after: str = "takeoff"       # the moment land_after_s counts from: takeoff or tracking
    rest_s: float = 1.0               # on the deck between touchdown and the next takeoff
    first_takeoff_s: float = 1.0

    def __post_init__(self) -> None:
        if self.land_after not in REFERENCES:
            raise ValueError(f"land_after: {self.land_after!r} is not one of {', '.join(REFERENCES)}")
        if self.attempts < 1:
            raise ValueError(f"attempts: {self.attempts} must be >= 1")


@dataclass
class Attempt:
    start_t: float
    end_t: float | None = None
    outcome: str | None = None        # "touchdown" or "relocalized"


class CycleMission:
    """Gives the signals for time t given the pipeline's last state; records the attempts."""

    def __init__(self, config: CycleConfig):
        self.config = config
        self.attempts: list[Attempt] = []
        self._state = State.LANDED
        self._ref_t: float | None = None
        self._landed_t: float | None = None

    @property
    def done(self) -> bool:
        return len(self.attempts) >= self.config.attempts and self.attempts[-1].outcome is not None

    def observe(self, t: float, state: State) -> None:
        """Record the pipeline's state after a step (transitions start and end attempts)."""
        prev, self._state = self._state, state
        if state == prev:
            return
        c = self.config
        if state == State.TAKING_OFF and c.land_after == "takeoff":
            self._ref_t = t
        elif state == State.TRACKING and (prev == State.RELOCALIZING or c.land_after == "tracking"
                                          or self._ref_t is None):
            self._ref_t = t
        elif state == State.LANDING:
            self.attempts.append(Attempt(start_t=t))
        if prev == State.LANDING and self.attempts and self.attempts[-1].outcome is None:
            if state == State.LANDED:
                self.attempts[-1].end_t, self.attempts[-1].outcome = t, "touchdown"
            elif state == State.RELOCALIZING:
                self.attempts[-1].end_t, self.attempts[-1].outcome = t, "relocalized"
            elif state == State.TRACKING:
                self.attempts[-1].end_t, self.attempts[-1].outcome = t, "aborted"
        if state == State.LANDED:
            self._landed_t = t

    def signals(self, t: float) -> frozenset[Signal]:
        c = self.config
        if len(self.attempts) >= c.attempts:
            return frozenset()
        if self._state == State.LANDED:
            start = c.first_takeoff_s if self._landed_t is None else self._landed_t + c.rest_s
            return frozenset({Signal.TAKEOFF}) if t >= start else frozenset()
        if self._state == State.TRACKING and self._ref_t is not None and t - self._ref_t >= c.land_after_s:
            return frozenset({Signal.LAND})
        return frozenset()
