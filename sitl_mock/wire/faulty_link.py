"""A MAVLink client link with the scenario's link faults (sitl_mock/sim/faults.py) between it and the wire.

It stands in for the server's per-client link (same write/flush/close/alive/sock/name), so the server
itself only decides, for what comes in, whether a message is lost. Out: each message is lost, or held
until its delay has passed on the simulated clock (in order: a stream does not reorder), and random
bytes are slipped in between messages when garbage is due.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Callable

from sitl_mock.sim.faults import LinkFaultModel


class FaultyLink:
    def __init__(self, inner, model: LinkFaultModel, clock: Callable[[], float]):
        self.inner = inner
        self.model = model
        self.clock = clock
        self._held: deque[tuple[float, bytes]] = deque()

    # The inner link's face, as the server uses it.
    @property
    def sock(self):
        return self.inner.sock

    @property
    def name(self) -> str:
        return self.inner.name

    @property
    def alive(self) -> bool:
        return self.inner.alive

    @alive.setter
    def alive(self, value: bool) -> None:
        self.inner.alive = value

    def write(self, data: bytes) -> bool:
        t = self.clock()
        if self.model.lose(t):
            return True                       # lost on the way, as over a radio: the sender cannot tell
        due = t + self.model.delay_s(t)
        if self._held and due < self._held[-1][0]:
            due = self._held[-1][0]
        self._held.append((due, data))
        self.flush()
        return True

    def flush(self) -> None:
        t = self.clock()
        garbage = self.model.garbage(t)
        if garbage:
            self.inner.write(garbage)
        while self._held and self._held[0][0] <= t:
            self.inner.write(self._held.popleft()[1])
        self.inner.flush()

    def close(self) -> None:
        self.inner.close()
