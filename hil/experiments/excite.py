"""Identification signals for ``hil experiment excite``: the request (V) as a function of rig time.

Each signal is a pure function of time, seeded, so a real-time run and a lockstep run of the same
seed send the same voltages at the same rig times. The run itself is ``hil run``'s (the CLI hands
the signal to the session as its command source): the task's recovery, the supervisor's limits,
bumpers, slew limit and e-stop all stay, so excitation is as safe as learning.

- ``prbs``: +-amplitude, a fresh random sign every ``hold`` seconds (a pseudo-random binary
  sequence: flat spectrum up to about 1 / (2 hold), the band a first-order motor lives in).
- ``chirp``: amplitude * sin of a phase whose frequency sweeps linearly from f0 to f1 Hz over the run.
- ``steps``: random levels in [-amplitude, amplitude], each held between ``hold`` and 4 ``hold``.
- ``ramps``: cycles of 4 to 8 ``hold`` each: a random high level in (0.2, 1] amplitude held for a
  quarter of the cycle, a straight ramp down to -amplitude over half of it, and -amplitude for the
  last quarter. Slow ramps pass through every level a threshold may lie at: the gripper's grip
  force falls through the can's weight and the can slips at a range of speeds before it is let go
  (and put back during the low quarter); a beam's ball stays free longer than under steps.

``--offset`` adds a constant to any of them (the gripper's drive range is asymmetric: -1.5..5 V).
Time counts from the run's first tick (:class:`FromStart`): a rig's clock is the host's monotonic
clock, hours past zero, while a lockstep run starts at 0.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

BLOCK = 4096  # values drawn at a time: a signal is a pure function of t without storing all of it


class Prbs:
    """+-``amplitude_V`` with a random sign every ``hold_s`` seconds (seeded)."""

    def __init__(self, amplitude_V: float, hold_s: float, seed: int) -> None:
        self.amplitude_V, self.hold_s = amplitude_V, hold_s
        self._seed = seed
        self._cache: dict[int, np.ndarray] = {}

    def _bit(self, i: int) -> float:
        block = i // BLOCK
        if block not in self._cache:
            if len(self._cache) > 4:
                self._cache.clear()
            rng = np.random.default_rng([self._seed, block])
            self._cache[block] = np.where(rng.random(BLOCK) < 0.5, -1.0, 1.0)
        return float(self._cache[block][i % BLOCK])

    def __call__(self, t: float) -> float:
        return self.amplitude_V * self._bit(max(0, math.floor(t / self.hold_s)))


class Chirp:
    """``amplitude_V`` sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T))): frequency f0 -> f1 Hz over T s."""

    def __init__(self, amplitude_V: float, f0_hz: float, f1_hz: float, duration_s: float) -> None:
        self.amplitude_V, self.f0, self.f1, self.duration_s = amplitude_V, f0_hz, f1_hz, duration_s

    def __call__(self, t: float) -> float:
        t = min(max(t, 0.0), self.duration_s)
        phase = self.f0 * t + (self.f1 - self.f0) * t * t / (2.0 * self.duration_s)
        return self.amplitude_V * math.sin(2.0 * math.pi * phase)


class Steps:
    """Random levels in [-amplitude, amplitude], each held ``hold_s`` .. 4 ``hold_s`` s (seeded)."""

    def __init__(self, amplitude_V: float, hold_s: float, seed: int, duration_s: float) -> None:
        rng = np.random.default_rng([seed, 1])
        n = max(1, math.ceil(duration_s / hold_s)) + 1
        lengths = rng.uniform(hold_s, 4 * hold_s, n)
        self._starts = np.concatenate(([0.0], np.cumsum(lengths)))
        self._levels = rng.uniform(-amplitude_V, amplitude_V, n + 1)

    def __call__(self, t: float) -> float:
        i = int(np.searchsorted(self._starts, t, side="right")) - 1
        return float(self._levels[min(max(i, 0), len(self._levels) - 1)])


class Offset:
    """``offset_V`` + ``signal(t)``."""

    def __init__(self, signal: Prbs | Chirp | Steps | Ramps, offset_V: float) -> None:
        self.signal, self.offset_V = signal, offset_V

    def __call__(self, t: float) -> float:
        return self.offset_V + self.signal(t)


class Ramps:
    """Hold high, ramp down, hold low: cycles of ``4 hold_s`` .. ``8 hold_s`` s (seeded)."""

    def __init__(self, amplitude_V: float, hold_s: float, seed: int, duration_s: float) -> None:
        rng = np.random.default_rng([seed, 2])
        n = max(1, math.ceil(duration_s / (4 * hold_s))) + 1
        self._lengths = rng.uniform(4 * hold_s, 8 * hold_s, n)
        self._starts = np.concatenate(([0.0], np.cumsum(self._lengths)))
        self._highs = amplitude_V * rng.uniform(0.2, 1.0, n)
        self.amplitude_V = amplitude_V

    def __call__(self, t: float) -> float:
        i = min(max(int(np.searchsorted(self._starts, t, side="right")) - 1, 0), len(self._lengths) - 1)
        x = min(max((t - self._starts[i]) / self._lengths[i], 0.0), 1.0)  # phase in the cycle
        high, low = float(self._highs[i]), -self.amplitude_V
        if x < 0.25:
            return high
        if x < 0.75:
            return high + (low - high) * (x - 0.25) / 0.5
        return low


class FromStart:
    """``signal(t - t0)`` with t0 the first time it is asked for (the run's first tick), s."""

    def __init__(self, signal: Prbs | Chirp | Steps | Ramps | Offset) -> None:
        self.signal = signal
        self._t0: float | None = None

    def __call__(self, t: float) -> float:
        if self._t0 is None:
            self._t0 = t
        return self.signal(t - self._t0)


def signal_from_args(args: argparse.Namespace, period_s: float) -> FromStart:
    """The signal ``hil experiment excite`` asked for (``--duration`` or ``--ticks`` sets its length).

    Raises:
        ValueError: for a chirp whose band is not below the rig's Nyquist frequency.
    """
    duration = args.duration if args.duration is not None else args.ticks * period_s
    signal: Prbs | Chirp | Steps | Ramps
    if args.signal == "prbs":
        signal = Prbs(args.amplitude, args.hold, args.seed)
    elif args.signal == "steps":
        signal = Steps(args.amplitude, args.hold, args.seed, duration)
    elif args.signal == "ramps":
        signal = Ramps(args.amplitude, args.hold, args.seed, duration)
    else:
        nyquist = 0.5 / period_s
        if not args.f0 < args.f1 < nyquist:
            raise ValueError(f"--f0 < --f1 < {nyquist:g} Hz (half the rig's tick rate) is needed")
        signal = Chirp(args.amplitude, args.f0, args.f1, duration)
    offset = args.offset
    if not math.isfinite(offset):
        raise ValueError("--offset must be finite")
    return FromStart(Offset(signal, offset) if offset else signal)
