"""Client-side limits for remote captioners: requests and tokens per sliding time window.

A provider's limits (e.g. OpenAI's RPM and TPM) are cheaper to respect than to discover through
429s. ``WindowLimiter`` admits a request only when the amounts admitted in the last ``window_s``
seconds plus this one stay within ``limit``; a token reservation made before a request (an
estimate) can be corrected to the real usage once the response arrives. Time comes from a clock
(``REAL_CLOCK`` by default), so tests run the limits on a clock that advances without waiting.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Callable

# where the limiters read the time and wait; tests pass one whose time advances without waiting
REAL_CLOCK = SimpleNamespace(monotonic=time.monotonic, sleep=asyncio.sleep)


@dataclass
class Reservation:
    """One admitted amount at time ``t``; ``amount`` may be corrected after the fact."""

    t: float
    amount: float


class WindowLimiter:
    """At most ``limit`` units in any ``window_s`` seconds (sliding window log).

    An amount larger than the whole limit is admitted alone in an empty window rather than never.
    Waiters are served in arrival order (one lock), so a large request is not starved by small ones.
    Bound to the event loop it is first used in; create one per loop.
    """

    def __init__(self, limit: float, window_s: float = 60.0, clock: SimpleNamespace = REAL_CLOCK) -> None:
        self.limit = float(limit)
        self.window_s = float(window_s)
        self._clock = clock
        self._log: deque[Reservation] = deque()
        self._lock = asyncio.Lock()

    def _expire(self, now: float) -> None:
        while self._log and self._log[0].t <= now - self.window_s:
            self._log.popleft()

    def _wait_time(self, amount: float, now: float) -> float:
        self._expire(now)
        used = sum(r.amount for r in self._log)
        if used + amount <= self.limit or not self._log:
            return 0.0
        # Free enough of the oldest entries to fit ``amount``.
        excess = used + amount - self.limit
        freed = 0.0
        for entry in self._log:
            freed += entry.amount
            if freed >= excess:
                return max(entry.t + self.window_s - now, 0.0) + 1e-4
        return max(self._log[-1].t + self.window_s - now, 0.0) + 1e-4

    async def acquire(self, amount: float | Callable[[], float] = 1.0) -> Reservation:
        """Wait until ``amount`` fits in the window, then record it. A callable amount is evaluated
        at each check, so an estimate that improves while waiting (e.g. from real usage) is used."""
        async with self._lock:
            while True:
                now = self._clock.monotonic()
                value = float(amount() if callable(amount) else amount)
                delay = self._wait_time(value, now)
                if delay <= 0:
                    reservation = Reservation(now, value)
                    self._log.append(reservation)
                    return reservation
                # corrections of earlier reservations may free room sooner: look again regularly
                await self._clock.sleep(min(delay, self.window_s / 20))

    @staticmethod
    def correct(reservation: Reservation, amount: float) -> None:
        """Replace an estimated amount with the real one (e.g. the tokens the server reported)."""
        reservation.amount = float(max(amount, 0.0))
