"""The fixed-period loop: absolute deadlines, overrun skipping, per-tick timing.

Deadlines are ``start + k * period`` on the clock, never "now + period", so timing errors do not
accumulate. A tick that ends after the next deadline has overrun: the loop skips every slot that
has already passed, counts them as missed, and resumes at the next future slot; it never bursts
ticks to catch up (a burst would hand the rig commands computed for moments already gone).

On a :class:`~hil.core.clock.VirtualClock` (lockstep) the same code runs: sleeping jumps to the
deadline, lateness is zero by construction and the compute time is still measured for real.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from hil.core.clock import Clock
from hil.core.stats import Histogram

STAGES = ("read", "filter", "learn", "safety", "write", "publish")


@dataclass
class LoopStats:
    """What the loop measured. Durations in us."""

    period_s: float
    ticks: int = 0
    overruns: int = 0  # missed slots (a tick that overran by 2.5 periods misses 2 or 3)
    overrun_ticks: int = 0  # ticks that ended after the next deadline
    lateness: Histogram = field(default_factory=Histogram)
    compute: Histogram = field(default_factory=Histogram)
    stages: dict[str, Histogram] = field(default_factory=lambda: {s: Histogram() for s in STAGES})
    # The same, over the ticks during which background work (the hybrid's retraining) ran:
    busy_ticks: int = 0
    busy_overruns: int = 0
    busy_lateness: Histogram = field(default_factory=Histogram)
    busy_compute: Histogram = field(default_factory=Histogram)

    def to_dict(self) -> dict[str, object]:
        return {
            "period_ms": round(self.period_s * 1e3, 3),
            "ticks": self.ticks,
            "lateness_us": self.lateness.summary(),
            "compute_us": self.compute.summary(),
            "stages_us": {k: h.summary() for k, h in self.stages.items() if h.count},
            "overruns": self.overruns,
            "overrun_ticks": self.overrun_ticks,
            "during_background_work": {
                "ticks": self.busy_ticks,
                "lateness_us": self.busy_lateness.summary(),
                "compute_us": self.busy_compute.summary(),
                "overruns": self.busy_overruns,
            },
        }


TickFunction = Callable[[int, float], bool]
"""``tick(k, deadline_s) -> keep_going``: runs one control cycle for slot ``k``."""


class FixedRateLoop:
    """Runs a tick function at a fixed period on an injected clock.

    Args:
        period_s: the sample period, s.
        clock: real (:class:`~hil.core.clock.MonotonicClock`) or virtual time.
        busy: True while background work runs (those ticks are also counted apart).
        on_slack: called after every tick with the next deadline (s), outside the measured compute
            time: garbage collection (:class:`hil.service.realtime.SlackCollector`).
    """

    def __init__(
        self,
        period_s: float,
        clock: Clock,
        busy: Callable[[], bool] | None = None,
        on_slack: Callable[[float], None] | None = None,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = period_s
        self.clock = clock
        self.busy = busy  # True while background work runs: its ticks are also counted apart
        # Called after each tick with the next deadline: work that must stay out of the tick (GC).
        self.on_slack = on_slack
        self.last_compute_us = 0.0  # the previous tick's compute time (telemetry's stats window)
        self.stats = LoopStats(period_s)
        self._stop = False

    def stop(self) -> None:
        """Ask the loop to stop after the tick in progress (safe from a signal handler)."""
        self._stop = True

    @property
    def stopping(self) -> bool:
        return self._stop

    def run(self, tick: TickFunction) -> None:
        """Run ``tick`` once per period until it returns False or :meth:`stop` is called."""
        clock = self.clock
        period = self.period_s
        stats = self.stats
        lateness = stats.lateness
        compute = stats.compute
        perf = time.perf_counter
        start = clock.now()
        k = 0
        while not self._stop:
            deadline = start + k * period
            clock.sleep_until(deadline)
            late_us = (clock.now() - deadline) * 1e6
            lateness.record(late_us)
            busy = self.busy is not None and self.busy()
            c0 = perf()
            keep_going = tick(k, deadline)
            compute_us = (perf() - c0) * 1e6
            compute.record(compute_us)
            self.last_compute_us = compute_us
            stats.ticks += 1
            k += 1
            if busy:
                stats.busy_ticks += 1
                stats.busy_lateness.record(late_us)
                stats.busy_compute.record(compute_us)
            if not keep_going:
                break
            behind = clock.now() - (start + k * period)
            if behind > 0:
                # Overran into slot k (and maybe more): skip to the first slot still in the future.
                missed = math.floor(behind / period) + 1
                stats.overruns += missed
                stats.overrun_ticks += 1
                if busy:
                    stats.busy_overruns += missed
                k += missed
            if self.on_slack is not None:
                self.on_slack(start + k * period)
