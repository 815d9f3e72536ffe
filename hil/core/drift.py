"""The drift watch: whether the filter's model still fits the rig, from its one-step predictions.

Each tick a Kalman filter predicts the next reading of every measured channel and says how far off
it may be (:class:`hil.core.filters.Innovation`: the innovation nu = z - H x_prior and its
predicted variance S). Where the model fits, nu / sqrt(S) is zero-mean with unit variance, so the
normalised innovation squared NIS = nu^2 / S has mean 1 and the mean of n of them is chi-square
with n degrees of freedom, over n. A model that no longer fits (a motor changed, a load added, a
sensor drifting) shows as a window whose NIS mean is larger than a fitting model's would be, or
whose mean innovation (the bias) is off zero.

:class:`DriftMonitor` keeps, per measured channel, the last ``drift_window_s`` of ticks and over the
samples among them the NIS mean and the bias, and compares them with bounds that a fitting model's
window crosses with a set probability:

* ``model_drift`` when the NIS mean exceeds the chi-square quantile for the window's sample count n
  at ``1 - drift_false_alarm`` (over n), or the bias in units of sqrt(S) exceeds the normal
  quantile at ``1 - drift_false_alarm / 2`` over sqrt(n);
* ``model_fits`` again once both are back within the same quantiles at ``drift_fits_level``: the
  gap between the two is the hysteresis, so a statistic near a bound cannot chatter.

What counts: an innovation the filter took (``GATE_USE``), and one taken after the gate had
rejected ``gate_max_rejects`` in a row (``GATE_RESYNC``), since rejections that persist are no
outliers but a prediction persistently off (a bias beyond the gate) - these count at the gate's
value, as does every innovation beyond it (clipped to ``gate_sigma``), so that a single real step
moves a window's mean by at most gate^2 / n while a persistent misfit still counts in full. What
does not count, and is reported per channel instead: innovations the gate rejected as outliers,
predictions outside the model's region (:data:`hil.core.filters.GATE_OUTSIDE`: impacts at the end
stops and bumpers), and missing or stale readings (older than half a period: the reading is not
this tick's, so the one-step prediction does not apply to it).

A channel with fewer than :data:`MIN_SAMPLES` samples in its window decides nothing (it keeps its
state). The filters without a model (differencing, raw) predict nothing and have no monitor.
"""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.core import drift_kernel as dk
from hil.core import numerics
from hil.core.filters import GATE_MISSING, GATE_OUTSIDE, GATE_REJECT, GATE_RESYNC, GATE_USE
from learners import jit

if TYPE_CHECKING:
    from collections.abc import Sequence

    from hil.core.filters import Filter, State

MIN_SAMPLES = 20
"""Fewest samples a window decides on: from 20 on, the Wilson-Hilferty chi-square quantile of
:func:`chi2_quantile` is within 1.2 % of the exact one at the tails used here (and above it, so the
false-alarm probability is at most the configured one)."""

RESUM_TICKS = 4096
"""Ticks between recomputations of the running sums from the windows: 4096 additions and
subtractions of numbers of at most gate^2 err by far less than the statistics resolve, and a
recomputation costs a pass over the windows (not to be paid every tick)."""

# What one tick of one channel is in the window, and what each gate status makes of it.
SAMPLE, RESYNC, GATED, OUTSIDE, MISSING = dk.SAMPLE, dk.RESYNC, dk.GATED, dk.OUTSIDE, dk.MISSING
_KIND_OF_GATE = {
    GATE_USE: SAMPLE,
    GATE_RESYNC: RESYNC,
    GATE_REJECT: GATED,
    GATE_OUTSIDE: OUTSIDE,
    GATE_MISSING: MISSING,
}


def normal_quantile(p: float) -> float:
    """The standard normal distribution's ``p`` quantile (0 < p < 1)."""
    return NormalDist().inv_cdf(p)


def chi2_quantile(p: float, k: int) -> float:
    """The chi-square distribution's ``p`` quantile for ``k`` degrees of freedom, by Wilson and
    Hilferty's cube-root normal approximation (no scipy at runtime; see :data:`MIN_SAMPLES`)."""
    c = 2.0 / (9.0 * k)
    return k * max(0.0, 1.0 - c + normal_quantile(p) * math.sqrt(c)) ** 3


class DriftMonitor:
    """Per measured channel the NIS mean and bias over a sliding window; events when the model
    stops fitting and when it fits again (see the module docstring). The tick is
    :func:`hil.core.drift_kernel.drift_tick` (interpreted by the reference core, compiled by the
    fast one); the windows, counts and sums live in its arrays.

    Args:
        channels: (name, unit) of each measured channel, in :attr:`State.innovation` order.
        period_s: the loop period, s.
        window_s: the window, s (``round(window_s / period_s)`` ticks, at least one).
        gate_sigma: the filter's gate, in standard deviations: innovations count clipped to it.
        false_alarm: tail probability of the ``model_drift`` bounds for a fitting model's window.
        fits_level: tail probability of the ``model_fits`` bounds (larger than ``false_alarm``).

    Raises:
        ValueError: for ``fits_level`` not above ``false_alarm``, or either outside (0, 1), or no
            channel.
    """

    def __init__(
        self,
        channels: Sequence[tuple[str, str]],
        *,
        period_s: float,
        window_s: float,
        gate_sigma: float,
        false_alarm: float,
        fits_level: float,
    ) -> None:
        if not 0.0 < false_alarm < fits_level < 1.0:
            raise ValueError(f"need 0 < false_alarm < fits_level < 1, got {false_alarm}, {fits_level}")
        if not channels:
            raise ValueError("a drift monitor needs at least one measured channel")
        self.period_s = period_s
        self.window_ticks = max(1, round(window_s / period_s))
        self.window_s = self.window_ticks * period_s
        self.gate_sigma = gate_sigma
        self.false_alarm = false_alarm
        self.fits_level = fits_level
        self._stale_s = 0.5 * period_s
        self._names = [(str(name), str(unit)) for name, unit in channels]
        # Bounds for every sample count a window can hold (index n): NIS mean and |bias| / sqrt(S).
        n_max = self.window_ticks
        drift_z = normal_quantile(1.0 - false_alarm / 2.0)
        fits_z = normal_quantile(1.0 - fits_level / 2.0)
        self.nis_drift = [math.inf] + [chi2_quantile(1.0 - false_alarm, n) / n for n in range(1, n_max + 1)]
        self.nis_fits = [math.inf] + [chi2_quantile(1.0 - fits_level, n) / n for n in range(1, n_max + 1)]
        self.bias_drift = [math.inf] + [drift_z / math.sqrt(n) for n in range(1, n_max + 1)]
        self.bias_fits = [math.inf] + [fits_z / math.sqrt(n) for n in range(1, n_max + 1)]
        c = len(self._names)
        self._kinds = np.zeros((c, n_max), dtype=np.int64)
        self._zs = np.zeros((c, n_max))
        self._nus = np.zeros((c, n_max))
        self._ints = np.zeros(dk.state_size(c), dtype=np.int64)
        self._counts = dk.counts_offset(c)
        self._sums = np.zeros((c, 3))
        self._bounds = np.array([self.nis_drift, self.bias_drift, self.nis_fits, self.bias_fits])
        self._kind_of_gate = np.zeros(max(_KIND_OF_GATE) + 1, dtype=np.int64)
        for status, kind in _KIND_OF_GATE.items():
            self._kind_of_gate[status] = kind
        self._innovations = np.zeros((c, 3))
        self._events = np.zeros(c, dtype=np.int64)
        self._kernel = jit.select(dk.drift_tick, numerics.fast())

    @classmethod
    def for_filter(cls, filt: Filter, config: Any, period_s: float) -> DriftMonitor | None:
        """The monitor of ``filt`` with the drift keys of its ``[filter]`` section ``config``, or None
        for a filter that predicts nothing (no ``MEASURED_CHANNELS``) or a section without them (a
        plugin's)."""
        keys = ("drift_window_s", "drift_false_alarm", "drift_fits_level", "gate_sigma")
        if not filt.MEASURED_CHANNELS or not all(hasattr(config, k) for k in keys):
            return None
        return cls(
            filt.MEASURED_CHANNELS,
            period_s=period_s,
            window_s=config.drift_window_s,
            gate_sigma=config.gate_sigma,
            false_alarm=config.drift_false_alarm,
            fits_level=config.drift_fits_level,
        )

    @property
    def drifting(self) -> bool:
        """True while any channel's model does not fit (from its ``model_drift`` to its ``model_fits``)."""
        return bool(self._ints[dk.I_DRIFTING : dk.I_DRIFTING + len(self._names)].any())

    # -- the tick --------------------------------------------------------------------------------
    def update(self, state: State) -> list[tuple[str, dict[str, Any]]]:
        """Take one tick's innovations; the events (kind, detail) it causes, usually none.

        Raises:
            ValueError: if ``state`` reports another number of innovations than the channels.
        """
        innovation = state.innovation
        if not innovation:
            return []
        inn = self._innovations
        if len(innovation) != inn.shape[0]:
            raise ValueError(f"{len(innovation)} innovations for {inn.shape[0]} measured channels")
        for c, (value, variance, status) in enumerate(innovation):
            inn[c, 0] = value
            inn[c, 1] = variance
            inn[c, 2] = status
        stale = not state.reading.frame_age_s <= self._stale_s  # NaN age: unknown, so stale
        happened = self._kernel(
            self._kinds, self._zs, self._nus, self._ints, self._sums, self._bounds, self._kind_of_gate,
            float(self.gate_sigma), MIN_SAMPLES, bool(stale), inn, self._events,
        )  # fmt: skip
        events: list[tuple[str, dict[str, Any]]] = []
        if happened:  # rare: the details
            for c, event in enumerate(self._events.tolist()):
                if event:
                    kind = "model_drift" if event == dk.DRIFT_EVENT else "model_fits"
                    events.append((kind, self._detail(c)))
        if self._ints[dk.I_PUSHES] >= RESUM_TICKS:  # the running sums start afresh from the windows
            self._ints[dk.I_PUSHES] = 0
            self._resum()
        return events

    def _resum(self) -> None:
        """Recompute the sums from the windows (the running ones collect rounding error): each
        exactly rounded (``math.fsum``), so the order of the window's entries does not matter."""
        length = int(self._ints[dk.I_LENGTH])
        for c in range(len(self._names)):
            kinds = self._kinds[c, :length].tolist()
            zs = self._zs[c, :length].tolist()
            nus = self._nus[c, :length].tolist()
            taken = [i for i, kind in enumerate(kinds) if kind <= RESYNC]
            self._sums[c, 0] = math.fsum(zs[i] * zs[i] for i in taken)
            self._sums[c, 1] = math.fsum(zs[i] for i in taken)
            self._sums[c, 2] = math.fsum(nus[i] for i in taken)

    def _channel_numbers(self, c: int) -> tuple[list[int], tuple[float, float, float], bool]:
        """Channel ``c``'s counts, sums (z^2, z, innovation) and drift flag: plain reads of numbers
        from the kernel's arrays, never the window."""
        base = self._counts + dk.N_KINDS * c
        sum_nis, sum_z, sum_nu = self._sums[c].tolist()
        counts = self._ints[base : base + dk.N_KINDS].tolist()
        return counts, (sum_nis, sum_z, sum_nu), bool(self._ints[dk.I_DRIFTING + c])

    def _detail(self, c: int) -> dict[str, Any]:
        """An event's detail: the channel, its window statistics and the bounds they were held to."""
        counts, (sum_nis, sum_z, sum_nu), drifting = self._channel_numbers(c)
        n = counts[SAMPLE] + counts[RESYNC]
        name, unit = self._names[c]
        return {
            "channel": name,
            "unit": unit,
            "nis_mean": sum_nis / n,
            "nis_bound": (self.nis_drift if drifting else self.nis_fits)[n],
            "bias": sum_nu / n,
            "bias_sigma": sum_z / n,
            "bias_bound_sigma": (self.bias_drift if drifting else self.bias_fits)[n],
            "samples": n,
            "window_s": self.window_s,
        }

    # -- what is published -----------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """The window's statistics per channel (telemetry ``stats.model``, ``/status``, metrics).

        Read from other threads while the loop updates: plain reads of numbers, never the window.
        """
        channels: dict[str, Any] = {}
        for c, (name, unit) in enumerate(self._names):
            counts, (sum_nis, sum_z, sum_nu), drifting = self._channel_numbers(c)
            n = counts[SAMPLE] + counts[RESYNC]
            decided = n >= MIN_SAMPLES and n <= self.window_ticks
            channels[name] = {
                "unit": unit,
                "samples": n,
                "nis_mean": sum_nis / n if n else None,
                "nis_bound": self.nis_drift[n] if decided else None,
                "bias": sum_nu / n if n else None,
                "bias_sigma": sum_z / n if n else None,
                "bias_bound_sigma": self.bias_drift[n] if decided else None,
                "resynced": counts[RESYNC],
                "gated": counts[GATED],
                "outside": counts[OUTSIDE],
                "missing": counts[MISSING],
                "drift": drifting,
            }
        return {
            "window_s": self.window_s,
            "window_ticks": self.window_ticks,
            "false_alarm": self.false_alarm,
            "fits_level": self.fits_level,
            "drift": self.drifting,
            "channels": channels,
        }


__all__ = ["MIN_SAMPLES", "DriftMonitor", "chi2_quantile", "normal_quantile"]
