"""The drift watch's tick for two measured channels as one kernel (the fast core's).

:meth:`hil.core.drift.DriftMonitor.update` (the reference) keeps each channel's window as a deque
of tuples; here the windows are rings in arrays and the same running sums are updated with the
same floating-point operations in the same order (the new sample added, then the oldest taken
away), so the statistics, and the events they cause, are bit for bit the reference's. Both
channels push one entry per tick, so the rings share their head and length.
"""

from __future__ import annotations

import math

import numpy as np

# Window kinds (hil.core.drift's SAMPLE .. MISSING) and each gate status's kind.
SAMPLE, RESYNC, GATED, OUTSIDE, MISSING = range(5)
# Int state: ring head and length, pushes since the sums were recomputed, drifting flags, counts.
I_HEAD, I_LENGTH, I_PUSHES, I_DRIFTING = 0, 1, 2, 3  # drifting: 3, 4
I_COUNTS = 5  # counts of channel c: 5 + 5 c .. 5 + 5 c + 4
I_SIZE = 15
NO_EVENT, DRIFT_EVENT, FITS_EVENT = 0, 1, 2


def drift_tick(
    kinds: np.ndarray,
    zs: np.ndarray,
    nus: np.ndarray,
    state: np.ndarray,
    sums: np.ndarray,
    bounds: np.ndarray,
    kind_of_gate: np.ndarray,
    gate: float,
    min_samples: int,
    stale: bool,
    v0: float,
    s0: float,
    g0: int,
    v1: float,
    s1: float,
    g1: int,
) -> int:
    """Push one tick's two innovations; the events as ``e0 + 3 * e1`` (``*_EVENT`` per channel).

    Args:
        kinds, zs, nus: the rings, (2, window) each: kind, normalised innovation clipped to the
            gate, innovation (the clipped one times its standard deviation).
        state: the int state (``I_*``), updated.
        sums: (2, 3) running sums of z^2, z and the innovation over each window's samples, updated.
        bounds: (4, window + 1): NIS-mean and bias bounds for drift, then for fits, by sample count.
        kind_of_gate: the window kind of each gate status (hil.core.filters' GATE_*).
        gate: the filter's gate in standard deviations.
        min_samples: fewest samples a window decides on.
        stale: the reading is older than half a period (every component counts as missing).
        v0, s0, g0, v1, s1, g1: each channel's innovation, its variance and its gate status.
    """
    window = kinds.shape[1]
    head = state[I_HEAD]
    full = state[I_LENGTH] == window
    events = 0
    for c in range(2):
        value, variance, status = (v0, s0, g0) if c == 0 else (v1, s1, g1)
        kind = MISSING if stale or not variance > 0.0 else kind_of_gate[status]
        base = I_COUNTS + 5 * c
        state[base + kind] += 1
        old_kind, old_z, old_nu = kinds[c, head], zs[c, head], nus[c, head]
        if kind <= RESYNC:
            sd = math.sqrt(variance)
            z = value / sd
            if z > gate:  # one real step weighs at most gate^2
                z = gate
            elif z < -gate:
                z = -gate
            nu = z * sd
            kinds[c, head], zs[c, head], nus[c, head] = kind, z, nu
            sums[c, 0] += z * z
            sums[c, 1] += z
            sums[c, 2] += nu
        else:
            kinds[c, head], zs[c, head], nus[c, head] = kind, 0.0, 0.0
        if full:  # the oldest entry leaves the window
            state[base + old_kind] -= 1
            if old_kind <= RESYNC:
                sums[c, 0] -= old_z * old_z
                sums[c, 1] -= old_z
                sums[c, 2] -= old_nu
        n = state[base + SAMPLE] + state[base + RESYNC]
        if n < min_samples:
            continue
        nis = sums[c, 0] / n
        bias = abs(sums[c, 1]) / n
        event = NO_EVENT
        if state[I_DRIFTING + c] == 0:
            if nis > bounds[0, n] or bias > bounds[1, n]:
                state[I_DRIFTING + c] = 1
                event = DRIFT_EVENT
        elif nis <= bounds[2, n] and bias <= bounds[3, n]:
            state[I_DRIFTING + c] = 0
            event = FITS_EVENT
        events += event * (1 if c == 0 else 3)
    state[I_HEAD] = (head + 1) % window
    if not full:
        state[I_LENGTH] += 1
    state[I_PUSHES] += 1
    return events
