"""Tests for hil.core.filters: the discretised beam model, the gated Kalman filter on the noisy simulator,
and seed 000's differencing estimator."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.linalg

from hil.config import BeamInitial, BeamNoise, BeamPhysics, KalmanConfig, SimBackendConfig
from hil.core.backend import Command, Fault, Reading
from hil.core.clock import VirtualClock
from hil.core.filters import (
    GATE_MISSING,
    GATE_OUTSIDE,
    GATE_REJECT,
    GATE_RESYNC,
    GATE_USE,
    BeamKalmanFilter,
    DifferencingFilter,
    beam_model,
)
from sim_backends.beam import BeamSim

PERIOD_S = 0.05
PHYSICS = BeamPhysics()
K = PHYSICS.rate_at_full_rad_s / PHYSICS.voltage_max_V
TAU = PHYSICS.tau_s
G = PHYSICS.g_m_s2


def continuous_matrix(physics: BeamPhysics) -> np.ndarray:
    """The augmented 5x5 linear model [x, v, th, w, u] with u held (u' = 0), from docs/icd.md."""
    k = physics.rate_at_full_rad_s / physics.voltage_max_V
    a = np.zeros((5, 5))
    a[0, 1] = 1.0
    a[1, 2] = -(5.0 / 7.0) * physics.g_m_s2
    a[2, 3] = 1.0
    a[3, 3] = -1.0 / physics.tau_s
    a[3, 4] = k / physics.tau_s
    return a


def integrate_rk4(a: np.ndarray, dt: float, steps: int) -> np.ndarray:
    phi = np.eye(5)
    h = dt / steps
    for _ in range(steps):
        k1 = a @ phi
        k2 = a @ (phi + 0.5 * h * k1)
        k3 = a @ (phi + 0.5 * h * k2)
        k4 = a @ (phi + h * k3)
        phi = phi + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return phi


# ---------------------------------------------------------------------- beam_model


def test_beam_model_matches_fine_euler_integration_over_one_period() -> None:
    f, b = beam_model(K, TAU, G, PERIOD_S)
    a = continuous_matrix(PHYSICS)
    n = 200_000
    euler = np.linalg.matrix_power(np.eye(5) + a * (PERIOD_S / n), n)  # n Euler steps of the ODE
    assert f == pytest.approx(euler[:4, :4], abs=2e-6)
    assert b == pytest.approx(euler[:4, 4:5], abs=2e-6)


@pytest.mark.parametrize("dt", [0.005, 0.05, 0.5, 2.0, 10.0])
def test_beam_model_matches_rk4_and_expm(dt: float) -> None:
    f, b = beam_model(K, TAU, G, dt)
    assert f.shape == (4, 4)
    assert b.shape == (4, 1)
    a = continuous_matrix(PHYSICS)
    rk4 = integrate_rk4(a, dt, max(200, round(dt / 1e-3)))
    ref = scipy.linalg.expm(a * dt)
    scale = max(1.0, float(np.max(np.abs(ref))))
    assert np.max(np.abs(rk4 - ref)) < 1e-9 * scale  # the reference agrees with itself
    assert np.max(np.abs(f - ref[:4, :4])) < 1e-9 * scale
    assert np.max(np.abs(b - ref[:4, 4:5])) < 1e-9 * scale


def test_beam_model_closed_form_entries() -> None:
    dt = PERIOD_S
    f, b = beam_model(K, TAU, G, dt)
    e = math.exp(-dt / TAU)
    assert f[0, 1] == pytest.approx(dt, abs=1e-12)
    assert f[2, 3] == pytest.approx(TAU * (1 - e), abs=1e-12)
    assert f[3, 3] == pytest.approx(e, abs=1e-12)
    assert f[1, 2] == pytest.approx(-(5 / 7) * G * dt, abs=1e-12)
    assert b[3, 0] == pytest.approx(K * (1 - e), abs=1e-12)
    assert b[2, 0] == pytest.approx(K * (dt - TAU * (1 - e)), abs=1e-12)
    # Nothing couples the ball back into the beam.
    assert np.all(f[2:, :2] == 0.0)


@pytest.mark.parametrize("dt", [0.0, 1e-12, 1e-9, 1e-6])
def test_beam_model_tends_to_identity_for_small_dt(dt: float) -> None:
    f, b = beam_model(K, TAU, G, dt)
    assert f == pytest.approx(np.eye(4), abs=20 * dt + 1e-15)
    assert b == pytest.approx(np.zeros((4, 1)), abs=20 * dt + 1e-15)
    if dt == 0.0:
        assert np.array_equal(f, np.eye(4))


# ---------------------------------------------------------------------- the noisy simulator run

# An open-loop profile that keeps the ball on the beam: the beam follows th(t) = TH cos(w t) exactly
# (motor inverse: K u = th' + tau th''), so the linear ball obeys x = A cos(w t) when it starts at
# x = A, at rest, on a beam tilted by TH. Slow enough that x th'^2 and sin th ~ th are negligible
# (the ball on a rocking beam is parametrically unstable for faster rocking), with roughness and
# damping off so that 20 s of open loop do not drift it into an end; sensor noise stays on.
AMPLITUDE_M = 0.1
OMEGA = 1.26  # rad/s (5 s period)
THETA = AMPLITUDE_M * OMEGA**2 / ((5 / 7) * G)
RUN_S = 20.0
BURN_IN = 20  # ticks for the filter to converge from its initial guess
SEEDS = range(20)


def profile_V(t: float) -> float:
    return -(THETA * OMEGA / K) * (math.sin(OMEGA * t) + TAU * OMEGA * math.cos(OMEGA * t))


def sine_config() -> SimBackendConfig:
    return SimBackendConfig(
        physics=BeamPhysics(roughness_m_s_sqrt_s=0.0, ball_damping_per_s=0.0),
        noise=BeamNoise(),
        initial=BeamInitial(position_m=AMPLITUDE_M, position_spread_m=0.0, angle_deg=math.degrees(THETA)),
    )


@dataclass
class Run:
    truth_x: np.ndarray
    truth_v: np.ndarray
    measured_x: np.ndarray
    kalman_x: np.ndarray
    kalman_v: np.ndarray
    diff_v: np.ndarray
    rejected: np.ndarray
    voltages: np.ndarray
    rejected_total: int
    outliers_total: int


def run_sine(seed: int) -> Run:
    clock = VirtualClock()
    sim = BeamSim(sine_config(), clock=clock, seed=seed)
    sim.open()
    kalman = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    diff = DifferencingFilter(PERIOD_S)
    u = profile_V(0.5 * PERIOD_S)  # sampled mid-period: the hold then tracks the smooth profile
    sim.write(Command(np.array([u])))
    rows = []
    for _ in range(round(RUN_S / PERIOD_S)):
        clock.advance(PERIOD_S)
        reading = sim.read()
        truth = sim.truth
        ks = kalman.update(reading, u)
        ds = diff.update(reading, u)
        rows.append(
            (
                truth["ball_position_m"],
                truth["ball_velocity_m_s"],
                reading.values[0],
                ks.x[0],
                ks.x[1],
                ds.x[1],
                ks.rejected,
                u,
            )
        )
        u = profile_V(clock.now() + 0.5 * PERIOD_S)
        sim.write(Command(np.array([u])))
    a = np.array(rows)
    outliers_total = int(np.sum(np.abs(a[:, 2] - a[:, 0]) > 0.008))
    a = a[BURN_IN:]
    return Run(*(a[:, i] for i in range(8)), kalman.rejected_total, outliers_total)


@pytest.fixture(scope="module")
def sine_runs() -> list[Run]:
    return [run_sine(seed) for seed in SEEDS]


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


def cat(runs: list[Run], field: str) -> np.ndarray:
    return np.concatenate([getattr(r, field) for r in runs])


def test_profile_keeps_ball_off_the_ends(sine_runs: list[Run]) -> None:
    for r in sine_runs:
        assert np.max(np.abs(r.truth_x)) < 0.15
        assert np.max(r.truth_x) > 0.08
        assert np.min(r.truth_x) < -0.08  # it really travels
        assert np.max(np.abs(r.voltages)) < 0.2
        assert np.max(np.abs(r.truth_v)) > 0.1


def test_kalman_position_beats_the_raw_sensor(sine_runs: list[Run]) -> None:
    truth = cat(sine_runs, "truth_x")
    raw = rms(cat(sine_runs, "measured_x") - truth)
    kalman = rms(cat(sine_runs, "kalman_x") - truth)
    assert raw > 0.002  # sigma 2 mm plus 1 % outliers
    assert kalman < 0.85 * 0.002  # better than the sensor's own sigma, outliers or not
    assert raw / kalman > 1.5
    for r in sine_runs:  # and on every run, not only on average
        assert rms(r.kalman_x - r.truth_x) < rms(r.measured_x - r.truth_x)


def test_kalman_velocity_beats_differencing(sine_runs: list[Run]) -> None:
    truth = cat(sine_runs, "truth_v")
    kalman = rms(cat(sine_runs, "kalman_v") - truth)
    diff = rms(cat(sine_runs, "diff_v") - truth)
    assert diff / kalman >= 3.0
    assert kalman < 0.02  # m/s, against a ball moving at up to 0.126 m/s
    for r in sine_runs:
        assert rms(r.diff_v - r.truth_v) / rms(r.kalman_v - r.truth_v) >= 3.0


def test_gating_rejects_the_outliers_and_little_else(sine_runs: list[Run]) -> None:
    residual = np.abs(cat(sine_runs, "measured_x") - cat(sine_runs, "truth_x"))
    rejected = cat(sine_runs, "rejected") > 0
    outlier = residual > 0.008  # 4 sigma of the sensor noise
    assert outlier.sum() > 40  # ~0.73 % of 7600: enough of them for the statistics to mean something
    assert (rejected & outlier).sum() >= 0.8 * outlier.sum()
    far = residual > 0.015  # well outside the gate, whatever the estimate's own error
    assert (rejected & far).sum() == far.sum()
    good = ~outlier
    assert (rejected & good).sum() < 0.005 * good.sum()
    rejected_total = sum(r.rejected_total for r in sine_runs)
    outliers_total = sum(r.outliers_total for r in sine_runs)
    assert 0.8 * outliers_total <= rejected_total <= 1.2 * outliers_total


# ---------------------------------------------------------------------- steps, NaNs, checkpoints


def still_sim(seed: int, *faults: Fault) -> tuple[BeamSim, VirtualClock]:
    cfg = SimBackendConfig(
        physics=BeamPhysics(roughness_m_s_sqrt_s=0.0),
        initial=BeamInitial(position_m=0.02, position_spread_m=0.0),
    )
    clock = VirtualClock()
    sim = BeamSim(cfg, clock=clock, seed=seed)
    for f in faults:
        sim.inject(f)
    sim.open()
    return sim, clock


STEP_AT_S = 2.025  # between ticks, so that the first faulty reading is the one at 2.05 s


@pytest.mark.parametrize("seed", range(6))
def test_persistent_step_is_accepted_after_gate_max_rejects(seed: int) -> None:
    config = KalmanConfig()
    sim, clock = still_sim(seed, Fault("offset", "ball_position_m", start_s=STEP_AT_S, magnitude=0.05))
    kf = BeamKalmanFilter(config, PERIOD_S)
    before, after = [], []
    for _ in range(120):
        clock.advance(PERIOD_S)
        s = kf.update(sim.read(), 0.0)
        (after if clock.now() > STEP_AT_S else before).append(s)
    x_true = sim.truth["ball_position_m"]
    assert x_true == 0.02
    assert abs(before[-1].x[0] - x_true) < 0.003
    n = config.gate_max_rejects
    for s in after[:n]:  # the jump looks like an outlier at first ...
        assert s.rejected == 1
        assert abs(s.x[0] - x_true) < 0.01  # coasting on its velocity estimate, not jumping 50 mm
    assert after[n].rejected == 0  # ... until it has persisted for gate_max_rejects ticks
    assert after[n].x[0] - x_true > 0.025
    for s in after[n + 10 :]:  # then the estimate follows within ~10 ticks and stays
        assert s.x[0] == pytest.approx(x_true + 0.05, abs=0.006)


def test_nan_readings_are_skipped() -> None:
    sim, clock = still_sim(
        3,
        Fault("dropout", "ball_position_m", start_s=1.025, duration_s=0.5),
        Fault("dropout", "beam_angle_rad", start_s=1.225, duration_s=0.5),
    )
    kf = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    states = []
    for _ in range(60):
        clock.advance(PERIOD_S)
        states.append(kf.update(sim.read(), 0.0))
    for s in states:
        assert np.all(np.isfinite(s.x))
        assert np.all(np.isfinite(s.variance))
    both_missing = [s for s in states if 1.225 < s.t < 1.525]
    assert both_missing
    assert all(s.rejected == 2 for s in both_missing)
    one_missing = [s for s in states if 1.025 < s.t < 1.225 or 1.525 < s.t < 1.725]
    assert all(s.rejected == 1 for s in one_missing)
    # Variances grow while nothing is measured, and the estimate is back on track afterwards.
    assert both_missing[-1].variance[0] > states[15].variance[0]
    assert states[-1].x[0] == pytest.approx(0.02, abs=0.003)
    assert states[-1].x[2] == pytest.approx(0.0, abs=0.003)


def test_nan_first_reading_initialises_finite() -> None:
    kf = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    s = kf.update(Reading(0.0, np.array([math.nan, math.nan, 0.0, 0.0])), 0.0)
    assert np.all(np.isfinite(s.x))
    s = kf.update(Reading(0.05, np.array([0.01, 0.0, 0.0, 0.0])), 0.0)
    assert np.all(np.isfinite(s.x))


def _readings(seed: int, ticks: int, *faults: Fault) -> list[Reading]:
    sim, clock = still_sim(seed, *faults)
    out = []
    for _ in range(ticks):
        clock.advance(PERIOD_S)
        out.append(sim.read())
    return out


def test_state_dict_round_trip_reproduces_next_estimate() -> None:
    readings = _readings(5, 80)
    a = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    for r in readings[:50]:
        a.update(r, 0.1)
    saved = a.state_dict()
    b = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    b.load_state_dict(saved)
    assert b.rejected_total == a.rejected_total
    for r in readings[50:]:
        sa, sb = a.update(r, 0.1), b.update(r, 0.1)
        assert np.array_equal(sa.x, sb.x)
        assert np.array_equal(sa.variance, sb.variance)
        assert sa.rejected == sb.rejected
    # The saved arrays are copies: the filter moving on does not change the checkpoint.
    c = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    c.load_state_dict(saved)
    assert np.array_equal(c.kf.x, saved["x"])


def test_state_dict_round_trip_during_gated_rejections() -> None:
    readings = _readings(5, 80, Fault("offset", "ball_position_m", start_s=2.025, magnitude=0.05))
    a = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    for r in readings[:42]:  # two ticks into the step: two consecutive rejections so far
        a.update(r, 0.0)
    assert a.consecutive_rejects()[0] == 2
    b = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    b.load_state_dict(a.state_dict())
    for r in readings[42:]:
        sa, sb = a.update(r, 0.0), b.update(r, 0.0)
        assert np.array_equal(sa.x, sb.x)


def test_load_state_dict_refuses_other_kind() -> None:
    kf = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    with pytest.raises(ValueError, match="differencing"):
        kf.load_state_dict(DifferencingFilter(PERIOD_S).state_dict())
    with pytest.raises(ValueError, match="kalman"):
        DifferencingFilter(PERIOD_S).load_state_dict(kf.state_dict())


def test_reset_forgets_and_reinitialises_from_next_reading() -> None:
    kf = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    for r in _readings(1, 30):
        kf.update(r, 0.0)
    kf.reset()
    assert kf.rejected_total == 0
    s = kf.update(Reading(9.0, np.array([-0.1, 0.05, 0.0, 0.0])), 0.0)
    assert s.x == pytest.approx([-0.1, 0.0, 0.05, 0.0])


def test_end_contact_projects_the_ball_onto_the_end() -> None:
    kf = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    s = kf.update(Reading(0.0, np.array([0.185, 0.0, 0.0, 1.0])), 0.0)
    assert s.x[0] == KalmanConfig().model_end_m
    assert s.x[1] <= 0.0
    s = kf.update(Reading(0.05, np.array([-0.185, 0.0, 1.0, 0.0])), 0.0)
    assert s.x[0] == -KalmanConfig().model_end_m
    assert s.x[1] >= 0.0


def test_kalman_uses_the_held_command() -> None:
    # Same readings, different held voltage: the beam-rate estimate must follow the voltage.
    readings = [Reading(0.05 * k, np.array([0.0, 0.0, 0.0, 0.0])) for k in range(5)]
    hi = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    lo = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    for r in readings:
        s_hi, s_lo = hi.update(r, 5.0), lo.update(r, -5.0)
    assert s_hi.x[3] > 0.1
    assert s_lo.x[3] < -0.1


# ---------------------------------------------------------------------- differencing


def test_differencing_velocity_is_difference_over_period() -> None:
    df = DifferencingFilter(PERIOD_S)
    seq = [(0.00, 0.010), (0.01, 0.012), (0.03, 0.011), (0.02, 0.011)]
    states = [df.update(Reading(0.05 * k, np.array([p, a, 0.0, 0.0])), 0.0) for k, (p, a) in enumerate(seq)]
    assert states[0].x == pytest.approx([0.0, 0.0, 0.010, 0.0])
    assert states[1].x == pytest.approx([0.01, 0.2, 0.012, 0.04])
    assert states[2].x == pytest.approx([0.03, 0.4, 0.011, -0.02])
    assert states[3].x == pytest.approx([0.02, -0.2, 0.011, 0.0])
    assert all(np.all(np.isnan(s.variance)) for s in states)
    assert all(s.rejected == 0 for s in states)
    assert states[2].t == pytest.approx(0.1)


def test_differencing_keeps_last_value_for_missing_data() -> None:
    df = DifferencingFilter(0.1)
    df.update(Reading(0.0, np.array([0.05, 0.02, 0.0, 0.0])), 0.0)
    s = df.update(Reading(0.1, np.array([math.nan, 0.03, 0.0, 0.0])), 0.0)
    assert s.x == pytest.approx([0.05, 0.0, 0.03, 0.1])
    assert s.rejected == 1
    s = df.update(Reading(0.2, np.array([0.07, math.nan, 0.0, 0.0])), 0.0)
    assert s.x == pytest.approx([0.07, 0.2, 0.03, 0.0])
    assert df.rejected_total == 2


def test_differencing_state_dict_round_trip() -> None:
    a = DifferencingFilter(PERIOD_S)
    a.update(Reading(0.0, np.array([0.05, 0.02, 0.0, 0.0])), 0.0)
    b = DifferencingFilter(PERIOD_S)
    b.load_state_dict(a.state_dict())
    r = Reading(0.05, np.array([0.06, 0.01, 0.0, 0.0]))
    assert np.array_equal(a.update(r, 0.0).x, b.update(r, 0.0).x)
    fresh = DifferencingFilter(PERIOD_S)
    fresh.load_state_dict(DifferencingFilter(PERIOD_S).state_dict())  # never updated: NaN prev
    assert fresh.update(r, 0.0).x[1] == 0.0


def test_kalman_config_variants_change_the_filter() -> None:
    tight = dataclasses.replace(KalmanConfig(), gate_sigma=1.0, gate_max_rejects=0)
    kf = BeamKalmanFilter(tight, PERIOD_S)
    kf.update(Reading(0.0, np.array([0.0, 0.0, 0.0, 0.0])), 0.0)
    s = kf.update(Reading(0.05, np.array([0.05, 0.0, 0.0, 0.0])), 0.0)
    assert s.rejected == 0  # gate_max_rejects = 0 accepts everything at once


# ---------------------------------------------------------------------- innovations (the drift watch)


def test_the_innovation_is_the_reading_against_the_one_step_prediction() -> None:
    readings = _readings(7, 40)
    kf = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    assert kf.update(readings[0], 0.0).innovation == ()  # the initialising tick predicts nothing
    c = KalmanConfig()
    r = np.diag([c.position_sigma_m**2, c.angle_sigma_rad**2])
    h = kf.kf.H
    for k, reading in enumerate(readings[1:]):
        u = 0.5 * (k % 3 - 1)
        x = kf.kf.F @ kf.kf.x + kf.kf.B * u
        p = kf.kf.F @ kf.kf.P @ kf.kf.F.T + kf.kf.Q
        s = kf.update(reading, u)
        nu = reading.values[:2] - (h @ x)[:, 0]
        assert [i.value for i in s.innovation] == pytest.approx(nu.tolist(), abs=1e-15)
        assert [i.variance for i in s.innovation] == pytest.approx(np.diag(h @ p @ h.T + r).tolist())
        assert [i.status for i in s.innovation] == [GATE_USE, GATE_USE]
    assert BeamKalmanFilter.MEASURED_CHANNELS == (("ball_position_m", "m"), ("beam_angle_rad", "rad"))


def test_a_step_shows_as_rejections_then_a_resync() -> None:
    sim, clock = still_sim(2, Fault("offset", "ball_position_m", start_s=STEP_AT_S, magnitude=0.05))
    kf = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    statuses = []
    for _ in range(60):
        clock.advance(PERIOD_S)
        s = kf.update(sim.read(), 0.0)
        if clock.now() > STEP_AT_S and len(statuses) < 6:
            statuses.append(s.innovation[0].status)
    assert statuses == [GATE_REJECT] * 4 + [GATE_RESYNC, GATE_USE]


def test_missing_readings_and_impacts_are_told_apart_from_the_gate() -> None:
    kf = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    kf.update(Reading(0.0, np.array([0.0, 0.0, 0.0, 0.0])), 0.0)
    s = kf.update(Reading(0.05, np.array([math.nan, 0.0, 0.0, 0.0])), 0.0)
    assert [i.status for i in s.innovation] == [GATE_MISSING, GATE_USE]
    # An end switch closed: the ball is at an end stop, which the linear model knows nothing of.
    s = kf.update(Reading(0.1, np.array([0.185, 0.0, 0.0, 1.0])), 0.0)
    assert s.innovation[0].status == GATE_OUTSIDE
    # The beam driven into its bumper: the prediction runs past it.
    kf = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    bumper = math.radians(KalmanConfig().model_bumper_deg)
    kf.update(Reading(0.0, np.array([0.0, bumper, 0.0, 0.0])), 10.0)
    s = kf.update(Reading(0.05, np.array([0.0, bumper, 0.0, 0.0])), 10.0)
    assert s.innovation[1].status == GATE_OUTSIDE


def test_the_differencing_filter_reports_no_innovation() -> None:
    df = DifferencingFilter(PERIOD_S)
    for reading in _readings(1, 3):
        assert df.update(reading, 0.0).innovation == ()
    assert DifferencingFilter.MEASURED_CHANNELS == ()
