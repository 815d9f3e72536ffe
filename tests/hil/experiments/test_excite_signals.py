"""The identification signals of hil experiment excite: pure functions of time, within their range."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from hil.experiments.excite import FromStart, Offset, Ramps, signal_from_args


def test_ramps_hold_high_ramp_down_and_hold_low_in_every_cycle() -> None:
    ramps = Ramps(3.0, 1.0, seed=4, duration_s=60.0)
    t = np.arange(0.0, 60.0, 0.01)
    u = np.array([ramps(x) for x in t])
    assert u.min() == pytest.approx(-3.0) and u.max() <= 3.0
    for start, length, high in zip(ramps._starts[:-2], ramps._lengths[:-1], ramps._highs[:-1], strict=False):
        assert 4.0 <= length <= 8.0 and 0.6 <= high <= 3.0
        phase = (t - start) / length
        hold = u[(phase >= 0.0) & (phase < 0.25)]
        ramp = u[(phase >= 0.25) & (phase < 0.75)]
        low = u[(phase >= 0.75) & (phase < 1.0)]
        assert np.all(hold == high) and np.all(low == -3.0)
        assert np.all(np.diff(ramp) < 0.0)  # a straight ramp down, through every level once
    assert Ramps(3.0, 1.0, seed=4, duration_s=60.0)(17.3) == ramps(17.3)  # seeded: the same signal


def test_an_offset_shifts_any_signal_and_must_be_finite() -> None:
    args = argparse.Namespace(
        signal="ramps", amplitude=3.0, hold=1.0, seed=1, duration=30.0, ticks=None, offset=1.5, f0=0.1, f1=3.0
    )
    shifted = signal_from_args(args, 0.017)
    assert isinstance(shifted, FromStart) and isinstance(shifted.signal, Offset)
    plain = Ramps(3.0, 1.0, 1, 30.0)
    assert all(shifted(t) == pytest.approx(1.5 + plain(t)) for t in np.arange(0.0, 30.0, 0.37))
    args.offset = float("nan")
    with pytest.raises(ValueError, match="offset"):
        signal_from_args(args, 0.017)


def test_a_signal_counts_from_the_first_tick_whatever_the_clock() -> None:
    """A rig's clock is the host's monotonic clock (hours past 0): the signal must still run, not
    sit at its last level."""
    args = argparse.Namespace(
        signal="steps", amplitude=3.0, hold=0.3, seed=2, duration=30.0, ticks=None, offset=0.0, f0=0.1, f1=3.0
    )
    lockstep, rig = signal_from_args(args, 0.017), signal_from_args(args, 0.017)
    t0 = 41426.5641
    times = np.arange(0.0, 30.0, 0.017)
    a = [lockstep(t) for t in times]
    b = [rig(t0 + t) for t in times]
    assert a == pytest.approx(b, abs=1e-9)
    assert len(set(np.round(b, 9))) > 20  # it moves
