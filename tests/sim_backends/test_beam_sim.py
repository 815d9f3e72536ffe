"""Tests for sim_backends.beam: closed-form physics, zero-order hold, sensor statistics, faults, registry.

Time is injected: every test drives the simulator with a VirtualClock (advance, then read/write).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hil.common.errors import BackendError, UnknownBackendError
from hil.config import BeamInitial, BeamNoise, BeamPhysics, SimBackendConfig
from hil.core.backend import BACKENDS, Command, Fault, Reading, create_backend
from hil.core.clock import VirtualClock
from sim_backends.beam import BeamSim

PERIOD_S = 0.05
K_RAD_S_PER_V = 2.0 / 10.0  # docs/icd.md: full command (10 V) turns the beam at 2 rad/s
TAU_S = 0.1
G = 9.81
BUMPER_RAD = math.radians(20.0)
END_M = 0.19

QUIET_NOISE = BeamNoise(
    position_sigma_m=0.0,
    outlier_probability=0.0,
    outlier_max_m=0.0,
    position_quantum_m=0.0,
    angle_sigma_rad=0.0,
    angle_quantum_rad=0.0,
)
QUIET_PHYSICS = BeamPhysics(roughness_m_s_sqrt_s=0.0, ball_damping_per_s=0.0)


def quiet_config(
    *, position_m: float = 0.0, angle_deg: float = 0.0, physics: BeamPhysics = QUIET_PHYSICS
) -> SimBackendConfig:
    """Noise off, no roughness, no damping, a deterministic start."""
    return SimBackendConfig(
        physics=physics,
        noise=QUIET_NOISE,
        initial=BeamInitial(position_m=position_m, position_spread_m=0.0, angle_deg=angle_deg),
    )


def make_sim(config: SimBackendConfig, seed: int = 0) -> tuple[BeamSim, VirtualClock]:
    clock = VirtualClock()
    sim = BeamSim(config, clock=clock, seed=seed)
    sim.open()
    return sim, clock


def volts(u: float, enable: bool = True) -> Command:
    return Command(np.array([u]), enable=enable)


def run(sim: BeamSim, clock: VirtualClock, seconds: float, dt: float = PERIOD_S) -> list[Reading]:
    readings = []
    for _ in range(round(seconds / dt)):
        clock.advance(dt)
        readings.append(sim.read())
    return readings


# ---------------------------------------------------------------------- physics against closed forms


@pytest.mark.parametrize("u", [5.0, -3.0, 1.0])
def test_beam_rate_follows_first_order_motor(u: float) -> None:
    sim, clock = make_sim(quiet_config())
    sim.write(volts(u))
    for t in (0.02, 0.05, 0.1):
        clock.advance(t - clock.now())
        sim.read()
        truth = sim.truth
        w_ss = K_RAD_S_PER_V * u
        assert truth["t"] == pytest.approx(t)
        assert truth["beam_rate_rad_s"] == pytest.approx(w_ss * (1 - math.exp(-t / TAU_S)), abs=1e-6)
        want_angle = w_ss * (t - TAU_S * (1 - math.exp(-t / TAU_S)))
        assert truth["beam_angle_rad"] == pytest.approx(want_angle, abs=1e-6)


def test_beam_rate_approaches_k_u() -> None:
    sim, clock = make_sim(quiet_config())
    sim.write(volts(1.5))  # 0.3 rad/s: 10 tau later the beam is at ~0.27 rad, short of the bumper
    run(sim, clock, 1.0)
    assert sim.truth["beam_rate_rad_s"] == pytest.approx(K_RAD_S_PER_V * 1.5, rel=1e-4)
    assert abs(sim.truth["beam_angle_rad"]) < BUMPER_RAD


def test_amplifier_saturates_at_voltage_max() -> None:
    sim, clock = make_sim(quiet_config())
    sim.write(volts(50.0))
    assert sim.truth["motor_voltage_V"] == 10.0
    clock.advance(0.1)
    sim.read()
    assert sim.truth["beam_rate_rad_s"] == pytest.approx(2.0 * (1 - math.exp(-1.0)), abs=1e-6)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_beam_stops_dead_at_bumper_and_stays_while_pushed(sign: float) -> None:
    sim, clock = make_sim(quiet_config())
    sim.write(volts(10.0 * sign))
    run(sim, clock, 0.5)  # 2 rad/s reaches 0.349 rad in well under 0.5 s
    for _ in range(10):
        clock.advance(PERIOD_S)
        sim.read()
        assert sim.truth["beam_angle_rad"] == sign * BUMPER_RAD
        assert sim.truth["beam_rate_rad_s"] == 0.0
    # Pushed the other way, it leaves the bumper.
    sim.write(volts(-10.0 * sign))
    run(sim, clock, 0.1)
    assert abs(sim.truth["beam_angle_rad"]) < BUMPER_RAD


def _ball_on_fixed_tilt_distance(physics: BeamPhysics, angle_deg: float, t: float) -> tuple[float, float]:
    """(distance rolled in t beyond x0 + v0 t, closed-form 0.5 a t^2) for a ball on a fixed tilt."""
    if angle_deg == 20.0:
        # Get the beam to a known angle by driving it onto its bumper, where it stops dead (rate
        # exactly 0); the ball is already rolling when the beam arrives, so x0 and v0 are taken there.
        sim, clock = make_sim(quiet_config(position_m=0.15, physics=physics))
        sim.write(volts(10.0))
        run(sim, clock, 0.3)
        sim.write(volts(0.0))
        assert sim.truth["beam_rate_rad_s"] == 0.0
    else:
        # A beam that starts tilted with u = 0 stays put (rate 0) and the ball starts at rest.
        sim, clock = make_sim(quiet_config(position_m=0.0, angle_deg=angle_deg, physics=physics))
    x0, v0 = sim.truth["ball_position_m"], sim.truth["ball_velocity_m_s"]
    theta = math.radians(angle_deg)
    assert sim.truth["beam_angle_rad"] == pytest.approx(theta, abs=1e-12)
    clock.advance(t)
    sim.read()
    assert sim.truth["beam_angle_rad"] == pytest.approx(theta, abs=1e-12)
    assert sim.truth["beam_rate_rad_s"] == 0.0
    assert abs(sim.truth["ball_position_m"]) < END_M  # never touched an end bumper
    a = -(5.0 / 7.0) * G * math.sin(theta)
    rolled = sim.truth["ball_position_m"] - x0 - v0 * t
    return rolled, 0.5 * a * t * t


@pytest.mark.parametrize("angle_deg", [5.0, -10.0])
def test_ball_on_fixed_tilt_accelerates_at_five_sevenths_g_sin_theta(angle_deg: float) -> None:
    rolled, closed = _ball_on_fixed_tilt_distance(QUIET_PHYSICS, angle_deg, 0.2)
    assert rolled == pytest.approx(closed, rel=0.01)


@pytest.mark.parametrize("angle_deg", [5.0, -10.0])
def test_ball_on_fixed_tilt_fine_substep(angle_deg: float) -> None:
    physics = dataclasses.replace(QUIET_PHYSICS, substep_s=1e-4)
    rolled, closed = _ball_on_fixed_tilt_distance(physics, angle_deg, 0.2)
    assert rolled == pytest.approx(closed, rel=0.01)


def test_ball_released_by_beam_on_bumper() -> None:
    rolled, closed = _ball_on_fixed_tilt_distance(QUIET_PHYSICS, 20.0, 0.1)
    assert rolled == pytest.approx(closed, rel=0.01)


def test_physics_does_not_depend_on_read_cadence() -> None:
    finals = []
    for dt in (0.05, 0.01, 0.001):
        sim, clock = make_sim(quiet_config(position_m=0.05, angle_deg=1.0))
        sim.write(volts(-1.0))
        run(sim, clock, 0.5, dt=dt)
        finals.append(sim.truth)
    for truth in finals[1:]:
        assert truth["t"] == pytest.approx(0.5)
        assert truth["ball_position_m"] == pytest.approx(finals[0]["ball_position_m"], abs=1e-5)
        assert truth["ball_velocity_m_s"] == pytest.approx(finals[0]["ball_velocity_m_s"], abs=1e-5)
        assert truth["beam_angle_rad"] == pytest.approx(finals[0]["beam_angle_rad"], abs=1e-9)


@pytest.mark.parametrize(("angle_deg", "end", "contact"), [(-10.0, END_M, 3), (10.0, -END_M, 2)])
def test_ball_stops_at_end_bumper_and_closes_contact(angle_deg: float, end: float, contact: int) -> None:
    sim, clock = make_sim(quiet_config(position_m=0.0, angle_deg=angle_deg))
    readings = run(sim, clock, 1.5)
    assert sim.truth["ball_position_m"] == end
    assert sim.truth["ball_velocity_m_s"] == 0.0
    last = readings[-1]
    assert last.values[contact] == 1.0
    assert last.values[5 - contact] == 0.0  # the other switch stays open
    assert last.values[0] == pytest.approx(end)
    # Before the ball arrived, both switches were open.
    assert readings[0].values[2] == 0.0
    assert readings[0].values[3] == 0.0
    # It stays there while the beam keeps tilting it into the bumper.
    run(sim, clock, 0.5)
    assert sim.truth["ball_position_m"] == end
    assert sim.truth["ball_velocity_m_s"] == 0.0


# ---------------------------------------------------------------------- zero-order hold


def test_command_acts_only_from_the_time_it_is_written() -> None:
    cfg = quiet_config(position_m=0.05, angle_deg=2.0)
    held, clock_a = make_sim(cfg)
    ref, clock_b = make_sim(cfg)  # u = 0 throughout
    clock_a.advance(0.05)
    clock_b.advance(0.05)
    held.write(volts(5.0))  # written at t = 0.05: integrates [0, 0.05) with u = 0 first
    ref.read()
    truth_held = held.truth
    truth_ref = ref.truth
    for key in ("t", "ball_position_m", "ball_velocity_m_s", "beam_angle_rad", "beam_rate_rad_s"):
        assert truth_held[key] == truth_ref[key], key
    assert truth_held["motor_voltage_V"] == 5.0
    # From t = 0.05 on, the voltage acts: the rate follows the step response started at 0.05.
    clock_a.advance(0.05)
    held.read()
    w_ss = K_RAD_S_PER_V * 5.0
    assert held.truth["beam_rate_rad_s"] == pytest.approx(w_ss * (1 - math.exp(-0.05 / TAU_S)), abs=1e-6)


def test_read_without_time_passing_does_not_move_the_physics() -> None:
    sim, clock = make_sim(quiet_config(position_m=0.05, angle_deg=2.0))
    clock.advance(0.05)
    sim.read()
    before = sim.truth
    sim.read()
    sim.write(volts(1.0))
    after = sim.truth
    assert {k: v for k, v in before.items() if k != "motor_voltage_V"} == {
        k: v for k, v in after.items() if k != "motor_voltage_V"
    }


# ---------------------------------------------------------------------- sensor statistics


@pytest.fixture(scope="module")
def still_ball_readings() -> tuple[np.ndarray, np.ndarray, float, float]:
    cfg = SimBackendConfig(
        physics=BeamPhysics(roughness_m_s_sqrt_s=0.0),
        noise=BeamNoise(),
        initial=BeamInitial(position_m=0.0123, position_spread_m=0.0, angle_deg=0.0),
    )
    sim, clock = make_sim(cfg, seed=12345)
    values = np.array([r.values for r in run(sim, clock, 20000 * PERIOD_S)])
    x, th = sim.truth["ball_position_m"], sim.truth["beam_angle_rad"]
    return values[:, 0], values[:, 1], x, th


def test_ball_held_still_for_noise_statistics(still_ball_readings: tuple[np.ndarray, ...]) -> None:
    _, _, x, th = still_ball_readings
    assert x == 0.0123
    assert th == 0.0


def test_position_noise_sigma_outliers_and_bounds(still_ball_readings: tuple[np.ndarray, ...]) -> None:
    pos, _, x, _ = still_ball_readings
    residual = pos - x
    assert len(residual) == 20000
    inlier = np.abs(residual) <= 0.008
    assert np.std(residual[inlier]) == pytest.approx(0.002, rel=0.05)
    assert abs(np.mean(residual[inlier])) < 1e-4
    outlier_fraction = 1.0 - inlier.mean()
    assert 0.005 <= outlier_fraction <= 0.016
    assert np.max(np.abs(residual)) <= 0.030 + 6 * 0.002
    assert np.max(np.abs(residual)) > 0.020  # outliers do reach far out (up to +-30 mm)


def test_readings_are_quantised(still_ball_readings: tuple[np.ndarray, ...]) -> None:
    pos, ang, _, _ = still_ball_readings
    for values, quantum in ((pos, 1e-4), (ang, 1e-4)):
        steps = values / quantum
        assert np.max(np.abs(steps - np.round(steps))) < 1e-6
    assert len(np.unique(pos)) > 30  # not trivially a constant


def test_angle_noise_sigma(still_ball_readings: tuple[np.ndarray, ...]) -> None:
    _, ang, _, th = still_ball_readings
    residual = ang - th
    assert np.std(residual) == pytest.approx(math.radians(0.2), rel=0.05)
    assert abs(np.mean(residual)) < 1e-4
    assert np.max(np.abs(residual)) < 6 * math.radians(0.2)


# ---------------------------------------------------------------------- determinism


def _reading_sequence(seed: int) -> np.ndarray:
    sim, clock = make_sim(SimBackendConfig(), seed=seed)
    out = []
    for k in range(200):
        sim.write(volts(0.5 * math.sin(0.1 * k)))
        clock.advance(PERIOD_S)
        out.append(sim.read().values)
    return np.array(out)


def test_same_seed_gives_identical_readings() -> None:
    a, b = _reading_sequence(7), _reading_sequence(7)
    assert np.array_equal(a, b)


def test_different_seeds_give_different_readings() -> None:
    a, b = _reading_sequence(7), _reading_sequence(8)
    assert not np.array_equal(a[:, 0], b[:, 0])
    assert not np.array_equal(a[:, 1], b[:, 1])


def test_reset_with_seed_replays_the_run() -> None:
    sim, clock = make_sim(SimBackendConfig(), seed=3)
    first = [r.values for r in run(sim, clock, 1.0)]
    sim.reset(seed=3)
    second = [r.values for r in run(sim, clock, 1.0)]
    assert np.array_equal(np.array(first), np.array(second))


# ---------------------------------------------------------------------- faults


def _twin_runs(fault: Fault, seconds: float = 1.5, u: float = 2.0) -> tuple[list[Reading], list[Reading]]:
    """The same seeded rig with and without ``fault``, driven by the same command."""
    cfg = SimBackendConfig(physics=BeamPhysics(roughness_m_s_sqrt_s=0.0))
    faulty, clock_f = make_sim(cfg, seed=11)
    clean, clock_c = make_sim(cfg, seed=11)
    faulty.inject(fault)
    faulty.write(volts(u))
    clean.write(volts(u))
    return run(faulty, clock_f, seconds), run(clean, clock_c, seconds)


def test_offset_fault_adds_magnitude_only_while_active() -> None:
    # Start and end between reads: summed float ticks (0.05 * 10 = 0.49999999999999994) must not matter.
    fault = Fault("offset", "ball_position_m", start_s=0.475, duration_s=0.5, magnitude=0.05)
    faulty, clean = _twin_runs(fault)
    n_active = 0
    for f, c in zip(faulty, clean, strict=True):
        active = 0.475 <= f.t < 0.975
        n_active += active
        assert f.values[0] - c.values[0] == pytest.approx(0.05 if active else 0.0, abs=1e-12)
        assert np.array_equal(f.values[1:], c.values[1:])
        assert f.faults == (frozenset({"offset"}) if active else frozenset())
        assert f.frame_age_s == 0.0
    assert n_active == 10


def test_stuck_fault_freezes_value_then_releases() -> None:
    fault = Fault("stuck", "beam_angle_rad", start_s=0.475, duration_s=0.5)
    faulty, clean = _twin_runs(fault)
    during = [(f, c) for f, c in zip(faulty, clean, strict=True) if 0.475 <= f.t < 0.975]
    assert len(during) == 10
    frozen = during[0][1].values[1]  # the value it had when the fault began
    for f, _ in during:
        assert f.values[1] == frozen
        assert "stuck" in f.faults
    assert len({c.values[1] for _, c in during}) > 1  # the beam really moved meanwhile
    for f, c in zip(faulty, clean, strict=True):
        if not 0.475 <= f.t < 0.975:
            assert np.array_equal(f.values, c.values)
            assert f.faults == frozenset()


def test_dropout_gives_nan_and_reports_the_fault() -> None:
    fault = Fault("dropout", "ball_position_m", start_s=0.475, duration_s=0.25)
    faulty, clean = _twin_runs(fault)
    for f, c in zip(faulty, clean, strict=True):
        if 0.475 <= f.t < 0.725:
            assert math.isnan(f.values[0])
            assert "dropout" in f.faults
            assert np.array_equal(f.values[1:], c.values[1:])
        else:
            assert np.array_equal(f.values, c.values)
            assert "dropout" not in f.faults


def test_noise_burst_adds_noise_of_given_sigma() -> None:
    fault = Fault("noise_burst", "beam_angle_rad", start_s=0.0, duration_s=math.inf, magnitude=0.05)
    cfg = SimBackendConfig(physics=BeamPhysics(roughness_m_s_sqrt_s=0.0), noise=QUIET_NOISE)
    sim, clock = make_sim(cfg, seed=5)
    sim.inject(fault)
    readings = run(sim, clock, 100.0)
    ang = np.array([r.values[1] for r in readings])
    assert np.std(ang) == pytest.approx(0.05, rel=0.1)
    assert all("noise_burst" in r.faults for r in readings)


def test_frame_loss_returns_stale_readings_with_growing_age() -> None:
    fault = Fault("frame_loss", None, start_s=0.475, duration_s=0.3, magnitude=1.0)
    faulty, _ = _twin_runs(fault)
    last_fresh = next(r for r in reversed(faulty) if r.t < 0.475)
    stale = [r for r in faulty if r.frame_age_s > 0]
    assert len(stale) == 6  # reads at 0.5 .. 0.75
    for k, r in enumerate(stale, start=1):
        assert r.t == last_fresh.t
        assert np.array_equal(r.values, last_fresh.values)
        assert r.frame_age_s == pytest.approx(k * PERIOD_S)
        assert "frame_loss" in r.faults
    after = [r for r in faulty if r.t >= 0.775]
    assert after
    assert all(r.frame_age_s == 0.0 and r.faults == frozenset() for r in after)
    assert after[0].t == pytest.approx(0.8)


def test_gain_fault_scales_the_motor_gain_from_its_start() -> None:
    """A motor or amplifier change during the run: the beam turns 1.3 times as fast from 1 s on."""
    sim, clock = make_sim(quiet_config())
    sim.inject(Fault("gain", None, start_s=1.0, duration_s=2.0, magnitude=1.3))
    sim.write(volts(0.3))  # 0.06 rad/s: 4 s later the beam is still off its bumper
    run(sim, clock, 1.0)
    assert sim.truth["beam_rate_rad_s"] == pytest.approx(K_RAD_S_PER_V * 0.3, rel=1e-4)
    readings = run(sim, clock, 1.0)
    assert sim.truth["beam_rate_rad_s"] == pytest.approx(1.3 * K_RAD_S_PER_V * 0.3, rel=1e-4)
    assert all(r.faults == frozenset() for r in readings)  # the rig's firmware knows nothing of it
    run(sim, clock, 2.0)  # the fault ended at 3 s
    assert sim.truth["beam_rate_rad_s"] == pytest.approx(K_RAD_S_PER_V * 0.3, rel=1e-3)


def test_gain_fault_needs_no_sensor_and_a_positive_factor_and_only_the_beam_has_it() -> None:
    sim, _ = make_sim(SimBackendConfig())
    for bad in (Fault("gain", "beam_angle_rad", magnitude=1.3), Fault("gain", None, magnitude=0.0)):
        with pytest.raises(ValueError, match="gain fault"):
            sim.inject(bad)
    from sim_backends.faults import FaultInjector

    with pytest.raises(ValueError, match="this simulator has none"):
        FaultInjector(sim.spec, np.random.default_rng(0)).inject(Fault("gain", None, magnitude=1.3))


def test_inject_unknown_sensor_raises_key_error() -> None:
    sim, _ = make_sim(SimBackendConfig())
    with pytest.raises(KeyError):
        sim.inject(Fault("offset", "ball_speed", magnitude=1.0))
    with pytest.raises(ValueError):
        sim.inject(Fault("offset", None, magnitude=1.0))


# ---------------------------------------------------------------------- contract edges


def test_read_and_write_before_open_raise_backend_error() -> None:
    sim = BeamSim(SimBackendConfig(), clock=VirtualClock(), seed=0)
    with pytest.raises(BackendError):
        sim.read()
    with pytest.raises(BackendError):
        sim.write(volts(1.0))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_command_raises_and_keeps_previous_voltage(bad: float) -> None:
    sim, _ = make_sim(SimBackendConfig())
    sim.write(volts(3.0))
    with pytest.raises(BackendError):
        sim.write(volts(bad))
    assert sim.truth["motor_voltage_V"] == 3.0


def test_disabled_command_holds_zero_volts() -> None:
    sim, _ = make_sim(SimBackendConfig())
    sim.write(volts(3.0))
    sim.write(volts(7.0, enable=False))
    assert sim.truth["motor_voltage_V"] == 0.0


def test_safe_sets_voltage_to_zero_and_is_idempotent() -> None:
    sim, clock = make_sim(quiet_config())
    sim.write(volts(5.0))
    run(sim, clock, 0.1)
    sim.safe()
    assert sim.truth["motor_voltage_V"] == 0.0
    snapshot = sim.truth
    sim.safe()
    assert sim.truth == snapshot
    run(sim, clock, 2.0)
    assert abs(sim.truth["beam_rate_rad_s"]) < 1e-6  # nothing drives the beam any more


def test_close_is_idempotent_and_makes_the_rig_safe() -> None:
    sim, clock = make_sim(SimBackendConfig())
    sim.write(volts(5.0))
    clock.advance(0.1)
    sim.close()
    assert sim.truth["motor_voltage_V"] == 0.0
    sim.close()
    with pytest.raises(BackendError):
        sim.read()


def test_context_manager_opens_and_closes() -> None:
    clock = VirtualClock()
    with BeamSim(SimBackendConfig(), clock=clock, seed=0) as sim:
        sim.write(volts(2.0))
        clock.advance(PERIOD_S)
        assert isinstance(sim.read(), Reading)
    assert sim.truth["motor_voltage_V"] == 0.0
    with pytest.raises(BackendError):
        sim.read()


def test_spec_names_sensors_and_actuator() -> None:
    sim, _ = make_sim(SimBackendConfig())
    assert [s.name for s in sim.spec.sensors] == [
        "ball_position_m",
        "beam_angle_rad",
        "left_contact",
        "right_contact",
    ]
    assert sim.spec.sensor_index("right_contact") == 3
    assert [a.name for a in sim.spec.actuators] == ["motor_voltage_V"]
    safe = sim.spec.safe_command()
    assert not safe.enable
    assert np.array_equal(safe.values, [0.0])


# ---------------------------------------------------------------------- registry


def test_registry_creates_beam_sim() -> None:
    assert "sim" in BACKENDS
    clock = VirtualClock()
    backend = create_backend("sim", SimBackendConfig(), clock=clock, seed=4)
    assert isinstance(backend, BeamSim)
    backend.open()
    clock.advance(PERIOD_S)
    assert backend.read().values.shape == (4,)
    backend.close()


def test_registry_seed_is_passed_through() -> None:
    def values(seed: int) -> np.ndarray:
        clock = VirtualClock()
        backend = create_backend("sim", SimBackendConfig(), clock=clock, seed=seed)
        backend.open()
        return np.array([r.values for r in run(backend, clock, 0.5)])  # type: ignore[arg-type]

    assert np.array_equal(values(4), values(4))
    assert not np.array_equal(values(4), values(5))


def test_registry_unknown_name_raises() -> None:
    with pytest.raises(UnknownBackendError, match="no backend named"):
        create_backend("no-such-rig", SimBackendConfig(), clock=VirtualClock(), seed=0)
    assert issubclass(UnknownBackendError, BackendError)
