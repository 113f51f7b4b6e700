"""Keeping a control rate: sleep coarsely until just before the tick, then busy-spin the last few hundred
microseconds, as ABC's robot nodes do (an OS sleep overshoots by 50 µs to a few ms; a spin does not)."""

from __future__ import annotations

import time

SPIN_S = 300e-6  #: the busy-spin before each tick


class Rate:
    """`sleep()` returns at each tick of a fixed schedule (t0 + k / hz). A tick missed by more than a period is
    not caught up with a burst: the schedule restarts from now, and `missed` counts the ticks dropped."""

    def __init__(self, hz: float, spin_s: float = SPIN_S):
        if hz <= 0:
            raise ValueError(f"rate {hz} Hz: expected > 0")
        self.period, self.spin_s = 1.0 / hz, spin_s
        self.next = time.perf_counter() + self.period
        self.missed = 0

    def sleep(self) -> float:
        """Wait for the next tick; returns how late it came (s, >= 0)."""
        remaining = self.next - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < self.next:
            pass
        now = time.perf_counter()
        late = now - self.next
        if late > self.period:
            self.missed += int(late // self.period)
            self.next = now + self.period
        else:
            self.next += self.period
        return late

    def reset(self) -> None:
        self.next = time.perf_counter() + self.period
