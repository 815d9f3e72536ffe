"""Sparse eligibility traces for the boxes learners: touch only the boxes whose trace is alive.

The SRV actor-critic (seed 000 eqs. 22-23) and the ASE/ACE of Barto, Sutton & Anderson (1983)
keep two weight rows (actor, critic) and two trace rows over the boxes, and on every tick update
every weight, ``w += err * (rate * trace)``, and decay every trace, ``trace *= lambda``. A box's
trace is non-zero only if the box was visited within the last few hundred ticks, so almost all of
that work (O(boxes) per tick) adds zeros. :class:`SparseTraces` keeps the list of boxes whose
trace is non-zero and runs the same two operations on those boxes only (O(active boxes)).

Exactness. Each touched box gets the dense code's operations in the dense code's order
(``w + err * (rate * trace)``, then ``trace * lambda``); an untouched box has a zero trace, to
which the dense code adds ``err * (rate * 0) = 0``, leaving its weight as it is. Boxes leave the
active set only on a *sweep*, which the learners run where the dense code flushes underflowing
traces (every 128 updates, :func:`learners.base.flush_underflow`): each trace below ``floor`` is
zeroed, and a box with no trace left is dropped. With ``floor`` = :data:`learners.base.UNDERFLOW`
the sweep zeroes exactly what the flush zeroes, and the learned state is bit-identical to the
dense one. A larger floor drops boxes sooner (fewer active boxes) and loses each dropped trace's
tail, at most ``floor / (1 - lambda) * rate * |err|`` per weight; for the SRV learner that is not
harmless however small the floor (docs/BENCHMARKS.md, "Sparse eligibility traces"): a box whose
critic weight stays exactly 0 instead of becoming -1e-40 does not search (sigma = s(q) is 0 at
q = 0), and the actor trace's increment eps does not shrink with sigma, so runs part ways.

The dense arrays stay the storage (the learners' ``state_dict`` layout does not change, so a
checkpoint moves between the dense and the sparse core); this class only adds the active list.
"""

from __future__ import annotations

import numpy as np

from learners import jit


@jit.kernel(
    "int64(float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], int64[::1], int64, uint8[::1],"
    " float64, boolean, boolean, boolean, float64, float64)"
)
def sparse_step(
    weights: np.ndarray,
    traces: np.ndarray,
    rates: np.ndarray,
    decays: np.ndarray,
    active: np.ndarray,
    n_active: int,
    member: np.ndarray,
    err: float,
    update: bool,
    decay: bool,
    sweep: bool,
    floor: float,
    limit: float,
) -> int:
    """One learn step over the active boxes; returns the new number of active boxes.

    For each of ``active[:n_active]`` (box j): if ``update``, ``weights[r, j] += err * (rates[r, 0]
    * traces[r, j])`` for both rows (eq. 22 / the 1983 w and v updates), then row 0 is clipped to
    ``[-limit, limit]`` (the SRV's mean limit; ``inf`` = none); if ``decay``, ``traces[r, j] *=
    decays[r, 0]`` (eq. 23 / e and x_bar); if ``sweep`` too, a trace below ``floor`` in magnitude
    is set to zero (the dense code's :func:`learners.base.flush_underflow`), and a box whose two
    traces are zero is unmarked in ``member`` and removed (``active`` is compacted in place).

    The one implementation of the sparse step: run as it is (the reference core) or compiled
    (:mod:`learners.jit`, the fast core): the same IEEE operations in the same order either way.
    """
    r0 = rates[0, 0]
    r1 = rates[1, 0]
    d0 = decays[0, 0]
    d1 = decays[1, 0]
    kept = 0
    for k in range(n_active):
        j = active[k]
        t0 = traces[0, j]
        t1 = traces[1, j]
        if update:
            w0 = weights[0, j] + err * (r0 * t0)
            # Same as np.clip (NaN stays NaN), applied only to the boxes that changed.
            if w0 < -limit:
                w0 = -limit
            elif w0 > limit:
                w0 = limit
            weights[0, j] = w0
            weights[1, j] = weights[1, j] + err * (r1 * t1)
        if decay:
            t0 = t0 * d0
            t1 = t1 * d1
            if sweep:
                if abs(t0) < floor:
                    t0 = 0.0
                if abs(t1) < floor:
                    t1 = 0.0
                if t0 == 0.0 and t1 == 0.0:
                    traces[0, j] = 0.0
                    traces[1, j] = 0.0
                    member[j] = 0
                    continue
            traces[0, j] = t0
            traces[1, j] = t1
        active[kept] = j
        kept += 1
    return kept


class SparseTraces:
    """The active boxes of a ``(2, n)`` trace array, and the learn step over them.

    Args:
        size: number of boxes n.
        floor: on a sweep, traces below this are zeroed and a box with none left leaves the active
            set (trace units, > 0; the traces' increments are ``1 - lambda``, 0.1-0.2 in the
            papers' settings; :data:`learners.base.UNDERFLOW` gives the dense code's results).
        fast: run the step compiled (:func:`learners.jit.select`), else interpreted.

    Raises:
        ValueError: if ``floor`` is not a positive finite number.
    """

    __slots__ = ("_active", "_kernel", "_member", "_member_view", "floor", "n_active", "touched")

    def __init__(self, size: int, floor: float, *, fast: bool = False) -> None:
        if not (np.isfinite(floor) and floor > 0.0):
            raise ValueError(f"trace floor must be a positive finite number, got {floor}")
        self.floor = float(floor)
        self._active = np.zeros(size, dtype=np.int64)  # box indices, the first n_active are live
        # bytearray: act() tests and sets membership at Python speed; the kernel sees a numpy view.
        self._member = bytearray(size)
        self._member_view = np.frombuffer(self._member, dtype=np.uint8)
        self.n_active = 0
        #: boxes the learn steps have touched so far (a cost counter for tests and benchmarks).
        self.touched = 0
        self._kernel = jit.select(sparse_step, fast)

    def mark(self, box: int) -> None:
        """Box ``box``'s trace was just incremented: keep it in the active set."""
        if not self._member[box]:
            self._member[box] = 1
            self._active[self.n_active] = box
            self.n_active += 1

    def step(
        self,
        weights: np.ndarray,
        traces: np.ndarray,
        rates: np.ndarray,
        decays: np.ndarray,
        err: float,
        *,
        update: bool,
        decay: bool,
        sweep: bool,
        limit: float = np.inf,
    ) -> None:
        """Update the active boxes' weights (if ``update``), decay their traces (if ``decay``) and,
        if ``sweep``, zero the traces below the floor and drop the boxes left with none."""
        self.touched += self.n_active
        if self.n_active:
            self.n_active = self._kernel(
                weights, traces, rates, decays, self._active, self.n_active,
                self._member_view, float(err), bool(update), bool(decay), bool(sweep), self.floor,
                float(limit),
            )  # fmt: skip

    def clear(self, traces: np.ndarray) -> None:
        """Zero the active boxes' traces and empty the set (the end of an episode)."""
        if self.n_active:
            live = self._active[: self.n_active]
            traces[:, live] = 0.0
            for box in live.tolist():
                self._member[box] = 0
            self.n_active = 0
