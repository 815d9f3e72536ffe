"""The drift watch's tick: the one implementation, run interpreted or compiled (:mod:`learners.jit`).

:meth:`hil.core.drift.DriftMonitor.update` hands each tick's innovations to :func:`drift_tick`,
which keeps each measured channel's window as a ring in arrays and the running sums over its
samples (the new sample added, then the oldest taken away), and decides the channel's
``model_drift`` and ``model_fits`` events against the bounds (the statistics and their reasons are
in :mod:`hil.core.drift`). Every channel pushes one entry per tick, so the rings share their head
and length. Scalar IEEE operations and libm's ``sqrt`` only: the same numbers under both cores and
on every CPU.
"""

from __future__ import annotations

import math

import numpy as np

from learners.jit import helper, kernel

# Window kinds (hil.core.drift's SAMPLE .. MISSING) and each gate status's kind.
SAMPLE, RESYNC, GATED, OUTSIDE, MISSING = range(5)
N_KINDS = 5
# Int state: ring head and length, pushes since the sums were recomputed, then per channel c its
# drifting flag (I_DRIFTING + c), then its counts of each kind (counts_offset(n) + N_KINDS c + kind).
I_HEAD, I_LENGTH, I_PUSHES, I_DRIFTING = 0, 1, 2, 3
NO_EVENT, DRIFT_EVENT, FITS_EVENT = 0, 1, 2
# Columns of the innovations array: the innovation, its variance, its gate status.
V_VALUE, V_VARIANCE, V_STATUS = 0, 1, 2


@helper
def counts_offset(channels: int) -> int:
    """Where the counts start in the int state of ``channels`` channels."""
    return I_DRIFTING + channels


def state_size(channels: int) -> int:
    """Length of the int state of ``channels`` channels."""
    return counts_offset(channels) + N_KINDS * channels


@kernel(
    "int64(int64[:, ::1], float64[:, ::1], float64[:, ::1], int64[::1], float64[:, ::1], float64[:, ::1],"
    " int64[::1], float64, int64, boolean, float64[:, ::1], int64[::1])"
)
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
    innovations: np.ndarray,
    events: np.ndarray,
) -> int:
    """Push one tick's innovations, one per channel; returns how many channels had an event.

    Args:
        kinds, zs, nus: the rings, (channels, window) each: kind, normalised innovation clipped to
            the gate, innovation (the clipped one times its standard deviation).
        state: the int state (``I_*``, :func:`state_size`), updated.
        sums: (channels, 3) running sums of z^2, z and the innovation over each window's samples.
        bounds: (4, window + 1): NIS-mean and bias bounds for drift, then for fits, by sample count.
        kind_of_gate: the window kind of each gate status (hil.core.filters' GATE_*).
        gate: the filter's gate in standard deviations.
        min_samples: fewest samples a window decides on.
        stale: the reading is older than half a period (every component counts as missing).
        innovations: (channels, 3): each channel's innovation, its variance and its gate status.
        events: (channels,), written: ``NO_EVENT``, ``DRIFT_EVENT`` or ``FITS_EVENT`` per channel.
    """
    channels = kinds.shape[0]
    window = kinds.shape[1]
    head = state[I_HEAD]
    full = state[I_LENGTH] == window
    counts = counts_offset(channels)
    happened = 0
    for c in range(channels):
        value = float(innovations[c, V_VALUE])
        variance = float(innovations[c, V_VARIANCE])
        kind = MISSING if stale or not variance > 0.0 else kind_of_gate[int(innovations[c, V_STATUS])]
        base = counts + N_KINDS * c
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
        events[c] = NO_EVENT
        n = state[base + SAMPLE] + state[base + RESYNC]
        if n < min_samples:
            continue
        nis = sums[c, 0] / n
        bias = abs(sums[c, 1]) / n
        if state[I_DRIFTING + c] == 0:
            if nis > bounds[0, n] or bias > bounds[1, n]:
                state[I_DRIFTING + c] = 1
                events[c] = DRIFT_EVENT
                happened += 1
        elif nis <= bounds[2, n] and bias <= bounds[3, n]:
            state[I_DRIFTING + c] = 0
            events[c] = FITS_EVENT
            happened += 1
    state[I_HEAD] = (head + 1) % window
    if not full:
        state[I_LENGTH] += 1
    state[I_PUSHES] += 1
    return happened
