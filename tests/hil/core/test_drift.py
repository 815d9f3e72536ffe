"""The drift watch (hil.core.drift): its bounds, what counts as a sample, the hysteresis, and the
monitor a rig gets for its filter."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from hil.config import GripperKalmanConfig, KalmanConfig, load_config
from hil.core.backend import Reading
from hil.core.clock import VirtualClock
from hil.core.drift import MIN_SAMPLES, DriftMonitor, chi2_quantile
from hil.core.filters import (
    GATE_MISSING,
    GATE_OUTSIDE,
    GATE_REJECT,
    GATE_RESYNC,
    GATE_USE,
    BeamKalmanFilter,
    DifferencingFilter,
    GripperKalmanFilter,
    Innovation,
    RawFilter,
    State,
)
from hil.core.rig import build_rig
from hil.core.session import RunOptions, Session

ROOT = Path(__file__).resolve().parents[3]
PERIOD_S = 0.05
CHANNELS = (("ball_position_m", "m"), ("beam_angle_rad", "rad"))
READING = Reading(0.0, np.zeros(4))


def monitor(window_s: float = 5.0) -> DriftMonitor:
    return DriftMonitor(
        CHANNELS, period_s=PERIOD_S, window_s=window_s, gate_sigma=4.0, false_alarm=1e-6, fits_level=0.01
    )


def state(*innovation: Innovation, reading: Reading = READING) -> State:
    return State(reading.t, np.zeros(4), np.zeros(4), reading, 0, innovation)


def fitting(rng: np.random.Generator, s: float = 4e-6) -> Innovation:
    """An innovation of a model that fits: drawn from N(0, S)."""
    return Innovation(float(rng.normal(0.0, math.sqrt(s))), s, GATE_USE)


def feed(m: DriftMonitor, innovations: list[tuple[Innovation, Innovation]]) -> list[tuple[str, dict]]:
    events = []
    for pair in innovations:
        events += m.update(state(*pair))
    return events


# ---------------------------------------------------------------------- the bounds


@pytest.mark.parametrize("p", [1e-6, 1e-4, 0.01])
@pytest.mark.parametrize("k", [MIN_SAMPLES, 50, 100, 294, 1000])
def test_the_chi_square_quantile_is_close_and_never_below_the_exact_one_in_the_far_tail(
    p: float, k: int
) -> None:
    exact = scipy.stats.chi2.ppf(1.0 - p, k)
    approx = chi2_quantile(1.0 - p, k)
    assert approx == pytest.approx(exact, rel=0.012)
    if p <= 1e-4:
        assert approx >= exact  # the false-alarm probability is at most the configured one


def test_the_bounds_are_the_window_sample_counts_quantiles() -> None:
    m = monitor()
    assert m.window_ticks == 100 and m.window_s == pytest.approx(5.0)
    assert m.nis_drift[100] == pytest.approx(scipy.stats.chi2.ppf(1 - 1e-6, 100) / 100, rel=2e-3)
    assert m.nis_fits[100] == pytest.approx(scipy.stats.chi2.ppf(0.99, 100) / 100, rel=2e-3)
    assert m.bias_drift[100] == pytest.approx(scipy.stats.norm.isf(0.5e-6) / 10.0)
    assert m.bias_fits[100] == pytest.approx(scipy.stats.norm.isf(0.005) / 10.0)
    assert all(m.nis_fits[n] < m.nis_drift[n] for n in range(1, 101))  # the hysteresis


def test_bounds_that_leave_no_hysteresis_are_refused() -> None:
    with pytest.raises(ValueError, match="false_alarm < fits_level"):
        DriftMonitor(CHANNELS, period_s=0.05, window_s=5.0, gate_sigma=4.0, false_alarm=0.01, fits_level=0.01)


# ---------------------------------------------------------------------- what counts


def test_a_fitting_model_raises_nothing_over_a_long_run() -> None:
    rng = np.random.default_rng(0)
    m = monitor()
    events = feed(m, [(fitting(rng), fitting(rng, 1e-5)) for _ in range(50_000)])  # ~42 min at 50 ms
    assert events == []
    stats = m.stats()
    assert stats["drift"] is False and stats["window_ticks"] == 100
    pos = stats["channels"]["ball_position_m"]
    assert pos["samples"] == 100 and pos["unit"] == "m"
    assert 0.6 < pos["nis_mean"] < 1.5 and abs(pos["bias_sigma"]) < 0.4


def test_a_bias_fires_model_drift_and_its_end_model_fits() -> None:
    rng = np.random.default_rng(1)
    m = monitor()
    s = 4e-6
    assert feed(m, [(fitting(rng, s), fitting(rng)) for _ in range(200)]) == []
    # The motor changed: the angle's predictions are off by one sigma, every tick.
    biased = [(fitting(rng, s), Innovation(float(rng.normal(2e-3, 2e-3)), s, GATE_USE)) for _ in range(200)]
    events = []
    for k, pair in enumerate(biased):
        for kind, detail in m.update(state(*pair)):
            events.append((k, kind, detail))
    assert [(kind, d["channel"]) for _, kind, d in events] == [("model_drift", "beam_angle_rad")]
    k, _, detail = events[0]
    assert k < 50, "a one-sigma bias is seen within half a window"
    assert set(detail) >= {"channel", "unit", "nis_mean", "bias", "bias_sigma", "samples", "window_s"}
    assert detail["bias"] > 0 and detail["window_s"] == pytest.approx(5.0) and detail["unit"] == "rad"
    assert m.drifting and m.stats()["channels"]["beam_angle_rad"]["drift"] is True
    back = feed(m, [(fitting(rng, s), fitting(rng, s)) for _ in range(200)])
    assert [(kind, d["channel"]) for kind, d in back] == [("model_fits", "beam_angle_rad")]
    assert not m.drifting


def test_gated_outliers_do_not_count_but_are_reported() -> None:
    rng = np.random.default_rng(2)
    m = monitor()
    pairs = []
    for k in range(5000):
        # One tick in ten an outlier 30 sigma off, which the gate rejected.
        pos = Innovation(0.06, 4e-6, GATE_REJECT) if k % 10 == 0 else fitting(rng)
        pairs.append((pos, fitting(rng)))
    assert feed(m, pairs) == []
    pos_stats = m.stats()["channels"]["ball_position_m"]
    assert pos_stats["gated"] == 10 and pos_stats["samples"] == 90


def test_a_persistent_bias_beyond_the_gate_counts() -> None:
    """The gate rejects it again and again and re-synchronises after each run of rejections: no
    outliers but a prediction persistently off, so it fires (at the gate's value)."""
    m = monitor()
    rng = np.random.default_rng(3)
    feed(m, [(fitting(rng), fitting(rng)) for _ in range(100)])
    pattern = [GATE_REJECT] * 4 + [GATE_RESYNC]
    pairs = [(Innovation(0.05, 4e-6, pattern[k % 5]), fitting(rng)) for k in range(100)]
    events = feed(m, pairs)
    assert [(kind, d["channel"]) for kind, d in events] == [("model_drift", "ball_position_m")]
    pos = m.stats()["channels"]["ball_position_m"]
    assert pos["resynced"] == 20 and pos["gated"] == 80 and pos["nis_mean"] == pytest.approx(16.0)


def test_one_real_step_weighs_at_most_the_gate() -> None:
    m = monitor()
    rng = np.random.default_rng(4)
    pairs = [(fitting(rng), fitting(rng)) for _ in range(300)]
    pairs[150] = (Innovation(1.0, 4e-6, GATE_RESYNC), pairs[150][1])  # 500 sigma: a real step
    assert feed(m, pairs) == []


def test_outside_missing_and_stale_ticks_are_no_samples() -> None:
    m = monitor()
    rng = np.random.default_rng(5)
    feed(m, [(fitting(rng), fitting(rng)) for _ in range(100)])
    off = Innovation(0.05, 4e-6, GATE_OUTSIDE)  # an impact at an end stop
    events = feed(m, [(off, Innovation(math.nan, 1e-5, GATE_MISSING)) for _ in range(30)])
    stale = Reading(0.0, np.zeros(4), frame_age_s=0.2)  # a lost frame: last tick's reading again
    for _ in range(30):
        events += m.update(
            state(Innovation(0.05, 4e-6, GATE_USE), Innovation(0.05, 1e-5, GATE_USE), reading=stale)
        )
    assert events == []
    pos, ang = m.stats()["channels"].values()
    assert pos["outside"] == 30 and pos["missing"] == 30 and pos["samples"] == 40
    assert ang["missing"] == 60


def test_a_window_with_too_few_samples_decides_nothing() -> None:
    m = monitor()
    events = feed(
        m, [(Innovation(0.05, 4e-6, GATE_USE), Innovation(0.05, 1e-5, GATE_USE))] * (MIN_SAMPLES - 1)
    )
    assert events == [] and m.stats()["channels"]["ball_position_m"]["nis_bound"] is None
    events = feed(m, [(Innovation(0.05, 4e-6, GATE_USE), Innovation(0.05, 1e-5, GATE_USE))])
    assert [kind for kind, _ in events] == ["model_drift", "model_drift"]


def test_the_running_sums_are_the_windows() -> None:
    m = monitor(window_s=1.0)
    rng = np.random.default_rng(6)
    for _ in range(1234):
        m.update(state(fitting(rng), fitting(rng)))
    assert m._ints[0 + 1] == m.window_ticks == 20  # the rings are full
    for c in range(2):  # the kernel's windows are rings in arrays: kind, z clipped to the gate
        taken = m._kinds[c] <= 1  # SAMPLE, RESYNC
        exact = math.fsum(z * z for z in m._zs[c][taken].tolist())
        assert m._sums[c, 0] == pytest.approx(exact, rel=1e-12, abs=1e-12)


# ---------------------------------------------------------------------- a rig's monitor


def test_filters_with_a_model_get_a_monitor_and_the_others_none() -> None:
    beam = DriftMonitor.for_filter(BeamKalmanFilter(KalmanConfig(), 0.05), KalmanConfig(), 0.05)
    gripper = GripperKalmanConfig(drift_window_s=2.0)
    grip = DriftMonitor.for_filter(GripperKalmanFilter(gripper, 0.017), gripper, 0.017)
    assert beam is not None and list(beam.stats()["channels"]) == ["ball_position_m", "beam_angle_rad"]
    assert grip is not None and list(grip.stats()["channels"]) == ["slip_mm_s", "force_mN"]
    assert grip.window_ticks == 118 and grip.gate_sigma == 5.0
    assert DriftMonitor.for_filter(DifferencingFilter(0.05), KalmanConfig(kind="differencing"), 0.05) is None
    assert DriftMonitor.for_filter(RawFilter(2), None, 0.017) is None


def test_a_session_reports_the_model_and_publishes_its_events() -> None:
    config = load_config(ROOT / "deploy" / "beam-sim.toml")
    clock = VirtualClock()
    rig = build_rig(config, clock=clock, seed=0, lockstep=True)
    seen: list[str] = []
    session = Session(
        rig,
        clock,
        RunOptions(lockstep=True, resume=False, checkpoints=False, max_ticks=200),
        on_event=lambda kind, detail: seen.append(kind),
    )
    session.run()
    model = session.telemetry_stats()["model"]
    assert model["window_s"] == pytest.approx(5.0) and model["drift"] is False
    assert model["channels"]["beam_angle_rad"]["samples"] == 100
    assert "model_drift" not in seen
    differencing = replace(config, filter=KalmanConfig(kind="differencing"))
    rig = build_rig(differencing, clock=VirtualClock(), seed=0, lockstep=True)
    assert rig.drift is None
    assert (
        Session(rig, clock, RunOptions(lockstep=True, resume=False, checkpoints=False)).telemetry_stats()[
            "model"
        ]
        is None
    )
