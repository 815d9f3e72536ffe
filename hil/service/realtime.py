"""Punctuality on real time: sleep-then-spin deadlines, SCHED_FIFO, CPU affinity, mlockall, GC in the slack.

Why each piece (measured on this project's VM, see docs/BENCHMARKS.md):

* **Sleep, then spin.** ``time.sleep`` wakes 50-500 us after its target (timer slack, the scheduler,
  a cold vCPU); that jitter *is* the lateness of a naive loop. :class:`SpinClock` sleeps until
  ``spin_us`` before the deadline and busy-waits the rest on ``time.monotonic``, which turns the
  wake-up jitter into spent CPU time instead of lateness. Only under a real-time policy, by
  default: under the normal scheduler the spinning thread uses up its fair share and is preempted
  for a whole slice, which is worse than sleeping (``RealtimeConfig.spin_needs_realtime``).
* **SCHED_FIFO and affinity** keep other processes from taking the CPU at the deadline. They are set
  on the *calling thread* only (Linux applies ``sched_setscheduler(0, ...)`` to the thread): the
  daemon calls :func:`apply_realtime` from the loop's thread after the telemetry and HTTP threads
  have started, so those stay SCHED_OTHER and cannot starve the loop. Threads the loop's thread
  starts later (the drivers' reader threads, opened with the backend) inherit the policy, which is
  what a sensor reader wants.
* **mlockall** keeps the daemon's memory resident: a page swapped out or evicted costs the tick
  milliseconds. On-fault (MCL_ONFAULT), so that zenoh's idle thread stacks are not populated.
* **The GIL switch interval**: a thread waiting for the GIL waits up to ``sys.getswitchinterval()``
  (5 ms by default) before it asks the holder to let go. The loop's thread waking at its deadline
  while the telemetry thread encodes a batch would wait that long; the interval is lowered to
  ``gil_switch_us``.
* **Garbage collection out of the tick.** CPython's automatic collection runs whenever allocations
  cross a threshold, i.e. inside whichever tick crosses it. After start-up :class:`SlackCollector`
  freezes everything allocated so far (``gc.freeze``: never scanned again), disables automatic
  collection and runs the same generational collections itself after a tick, only when at least
  ``gc_slack_us`` remain before the next deadline.

Each privileged step is tried; where the process is not permitted (no CAP_SYS_NICE, an RLIMIT, a
CPU that does not exist), :func:`apply_realtime` returns one warning line for it and carries on.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno as errno_module
import gc
import os
import sys
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from hil.core.clock import MonotonicClock
from hil.core.stats import Histogram

if TYPE_CHECKING:
    from hil.config import RealtimeConfig

MCL_CURRENT = 1  # <sys/mman.h>
MCL_FUTURE = 2
MCL_ONFAULT = 4  # Linux >= 4.4: lock pages as they are touched, not the whole mapping at once
GC_FORCE_FACTOR = 50  # collect even without slack once generation 0 holds this many thresholds


class SpinClock(MonotonicClock):
    """Real time that sleeps to ``spin_s`` before a deadline and busy-waits the rest.

    Args:
        spin_s: how long before the deadline to stop sleeping, s (0: plain sleep).

    Raises:
        ValueError: for a negative ``spin_s``.
    """

    def __init__(self, spin_s: float) -> None:
        if not spin_s >= 0.0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s!r}")
        self.spin_s = float(spin_s)

    def sleep_until(self, deadline_s: float) -> None:
        mono = time.monotonic
        remaining = deadline_s - mono()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while mono() < deadline_s:
            pass


@dataclass
class RealtimeReport:
    """What :func:`apply_realtime` set, and what it could not (one line each)."""

    sched_fifo_priority: int = 0
    cpu_affinity: tuple[int, ...] = ()
    mlockall: bool = False
    gil_switch_us: float = 0.0
    realtime_policy: bool = False  # the thread runs SCHED_FIFO or SCHED_RR (set here or inherited)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "realtime_policy": self.realtime_policy,
            "sched_fifo_priority": self.sched_fifo_priority,
            "cpu_affinity": list(self.cpu_affinity),
            "mlockall": self.mlockall,
            "gil_switch_us": self.gil_switch_us,
            "warnings": list(self.warnings),
        }


def _mlockall() -> str | None:
    """Lock current and future pages; returns the error text, or None on success.

    With MCL_ONFAULT where the kernel has it: plain MCL_CURRENT | MCL_FUTURE populates every mapping
    in full, and zenoh's runtime threads' 8 MiB stacks alone took the daemon from 119 MB to 424 MB
    resident (measured, gripper-sim). On-fault locking keeps what is touched resident (no major
    faults, nothing swapped out) at the cost of one minor fault per page on its first touch, which
    start-up has done for everything the loop uses.
    """
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return "no C library found"
    libc = ctypes.CDLL(libc_name, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
        return None
    if ctypes.get_errno() == errno_module.EINVAL and libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        return None  # a kernel without MCL_ONFAULT
    err = ctypes.get_errno()
    return f"{os.strerror(err)} (errno {err}; needs CAP_IPC_LOCK or a larger RLIMIT_MEMLOCK)"


def apply_realtime(config: RealtimeConfig) -> RealtimeReport:
    """Apply ``[realtime]`` to the calling thread and process, as far as permitted.

    Call it from the thread that runs the loop, after the helper threads have started.

    Returns:
        what was applied, with one warning per step that was asked for but refused.
    """
    report = RealtimeReport()
    if config.gil_switch_us > 0.0:
        sys.setswitchinterval(config.gil_switch_us * 1e-6)
        report.gil_switch_us = config.gil_switch_us
    if config.cpu_affinity:
        try:
            os.sched_setaffinity(0, set(config.cpu_affinity))
            report.cpu_affinity = tuple(sorted(os.sched_getaffinity(0)))
        except (OSError, ValueError) as exc:
            report.warnings.append(
                f"CPU affinity {list(config.cpu_affinity)} not set: {exc} "
                f"(this machine has CPUs {sorted(os.sched_getaffinity(0))})"
            )
    if config.sched_fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(config.sched_fifo_priority))
            report.sched_fifo_priority = config.sched_fifo_priority
        except OSError as exc:
            report.warnings.append(
                f"SCHED_FIFO {config.sched_fifo_priority} not set: {exc.strerror or exc} (needs CAP_SYS_NICE "
                "or RLIMIT_RTPRIO; under systemd set CPUSchedulingPolicy=fifo in the unit)"
            )
    report.realtime_policy = os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    if config.mlockall:
        error = _mlockall()
        if error is None:
            report.mlockall = True
        else:
            report.warnings.append(f"mlockall not done: {error}")
    return report


class SlackCollector:
    """Generational garbage collection run after a tick, in the time left before the next deadline.

    On construction (after start-up): ``gc.collect()`` once, ``gc.freeze()``, ``gc.disable()``. Each
    call then runs the collection CPython's automatic collector would have run by now (generation 0
    past its threshold, 1 or 2 when their counts say so), but only when at least ``slack_s`` remain
    before ``next_deadline_s``; it collects regardless once generation 0 has grown to
    ``GC_FORCE_FACTOR`` thresholds, so a loop that never has slack cannot grow without bound.
    :meth:`close` re-enables automatic collection.

    Args:
        slack_s: time that must be left before the next deadline to collect, s.
        now: the loop clock's ``now`` (s).
    """

    def __init__(self, slack_s: float, now: Any) -> None:
        self.slack_s = float(slack_s)
        self._now = now
        self.thresholds = gc.get_threshold()
        self.collections = [0, 0, 0]
        self.deferred = 0
        self.forced = 0
        self.duration = Histogram()
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        self.frozen = gc.get_freeze_count()
        self._closed = False

    def __call__(self, next_deadline_s: float) -> None:
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = self.thresholds
        if c0 < t0:
            return
        forced = c0 >= GC_FORCE_FACTOR * t0
        if not forced and next_deadline_s - self._now() < self.slack_s:
            self.deferred += 1
            return
        generation = 2 if (c1 >= t1 and c2 >= t2) else 1 if c1 >= t1 else 0
        start = time.perf_counter()
        gc.collect(generation)
        self.duration.record((time.perf_counter() - start) * 1e6)
        self.collections[generation] += 1
        self.forced += forced

    def stats(self) -> dict[str, Any]:
        return {
            "frozen_objects": self.frozen,
            "collections": list(self.collections),
            "deferred": self.deferred,
            "forced": self.forced,
            "duration_us": self.duration.summary(),
        }

    def close(self) -> None:
        """Automatic collection back on (as it was before), the frozen objects back in the heap."""
        if self._closed:
            return
        self._closed = True
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()
