"""The fixed-period loop: absolute deadlines, overrun skipping, timing records."""

from __future__ import annotations

import math

import pytest

from hil.core.clock import VirtualClock
from hil.core.loop import FixedRateLoop
from hil.core.stats import Histogram


def test_deadlines_are_absolute_and_lockstep_has_no_lateness() -> None:
    clock = VirtualClock(start_s=10.0)
    loop = FixedRateLoop(0.05, clock)
    seen: list[float] = []

    def tick(k: int, deadline: float) -> bool:
        seen.append(deadline)
        assert clock.now() == deadline
        return k < 99

    loop.run(tick)
    assert len(seen) == 100
    assert seen == [pytest.approx(10.0 + 0.05 * k, abs=1e-12) for k in range(100)]
    assert loop.stats.ticks == 100
    assert loop.stats.overruns == 0
    assert loop.stats.lateness.max_us == 0.0


def test_overrun_skips_missed_slots_and_counts_them_without_bursting() -> None:
    clock = VirtualClock()
    loop = FixedRateLoop(0.05, clock)
    slots: list[float] = []
    # Tick 3 stalls 0.12 s (2.4 periods): slots 4 and 5 have passed when it ends; resume at 6.
    stalls = {3: 0.12}

    def tick(k: int, deadline: float) -> bool:
        slots.append(round(deadline / 0.05))
        clock.advance(stalls.get(len(slots) - 1, 0.001))
        return len(slots) < 8

    loop.run(tick)
    assert slots == [0, 1, 2, 3, 6, 7, 8, 9]
    assert loop.stats.overruns == 2
    assert loop.stats.overrun_ticks == 1


def test_late_wakeup_is_recorded_as_lateness() -> None:
    class LateClock(VirtualClock):
        def sleep_until(self, deadline_s: float) -> None:
            super().sleep_until(deadline_s)
            self.advance(0.002)  # the OS wakes us 2 ms late

    loop = FixedRateLoop(0.05, LateClock())
    loop.run(lambda k, d: k < 9)
    assert loop.stats.lateness.percentile(50) == pytest.approx(2000.0, abs=1.0)


def test_stop_request_ends_after_current_tick() -> None:
    loop = FixedRateLoop(0.05, VirtualClock())

    def tick(k: int, deadline: float) -> bool:
        if k == 4:
            loop.stop()
        return True

    loop.run(tick)
    assert loop.stats.ticks == 5


def test_histogram_percentiles() -> None:
    h = Histogram()
    for v in range(1, 1001):  # 1..1000 us
        h.record(float(v) - 0.5)
    assert h.percentile(50) == pytest.approx(500, abs=1)
    assert h.percentile(99) == pytest.approx(990, abs=1)
    h.record(50_000.0)
    assert h.max_us == 50_000.0
    big = Histogram()
    for _ in range(100):
        big.record(12_345.0)
    assert big.percentile(50) == pytest.approx(12_345.0, rel=0.02)
    assert math.isnan(Histogram().percentile(50))


def test_invalid_period() -> None:
    with pytest.raises(ValueError):
        FixedRateLoop(0.0, VirtualClock())
