"""Tests for sim_backends.bullet.beam: the backend contract, physics sanity against the analytic
model's closed forms, lockstep through the whole loop, and the analytic-vs-pybullet crosscheck.

Every test drives the simulator with a VirtualClock; a leak fixture fails a test that leaves a
pybullet client connected.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from hil.common.errors import BackendError
from hil.config import BeamInitial, BeamNoise, BeamPhysics, SimBackendConfig, load_config
from hil.config.bullet import BulletBeamConfig
from hil.core.backend import BACKENDS, Command, Fault, create_backend
from hil.core.clock import VirtualClock
from sim_backends.beam import BeamSim
from sim_backends.bullet.beam import BulletBeam

ROOT = Path(__file__).resolve().parents[2]
BEAM_BULLET = ROOT / "deploy" / "beam-bullet.toml"
PERIOD_S = 0.05
G = 9.81
END_M = 0.19
BUMPER_RAD = math.radians(20.0)
QUIET_NOISE = BeamNoise(
    position_sigma_m=0.0,
    outlier_probability=0.0,
    outlier_max_m=0.0,
    position_quantum_m=0.0,
    angle_sigma_rad=0.0,
    angle_quantum_rad=0.0,
)
QUIET_PHYSICS = BeamPhysics(roughness_m_s_sqrt_s=0.0, ball_damping_per_s=0.0)


@pytest.fixture(autouse=True)
def no_leaked_clients() -> Iterator[None]:
    yield
    # pybullet numbers clients from 0; a test that closes its rigs leaves none connected.
    leaked = [cid for cid in range(32) if p.isConnected(physicsClientId=cid)]
    for cid in leaked:
        p.disconnect(physicsClientId=cid)
    assert not leaked, f"test left pybullet clients connected: {leaked}"


def quiet(*, position_m: float = 0.0, angle_deg: float = 0.0) -> BulletBeamConfig:
    return BulletBeamConfig(
        physics=QUIET_PHYSICS,
        noise=QUIET_NOISE,
        initial=BeamInitial(position_m=position_m, position_spread_m=0.0, angle_deg=angle_deg),
    )


def make(config: BulletBeamConfig | None = None, seed: int = 0) -> tuple[BulletBeam, VirtualClock]:
    clock = VirtualClock()
    beam = BulletBeam(config or BulletBeamConfig(), clock=clock, seed=seed)
    beam.open()
    return beam, clock


def volts(u: float) -> Command:
    return Command(np.array([u]))


def run(beam: BulletBeam, clock: VirtualClock, seconds: float) -> list[np.ndarray]:
    out = []
    for _ in range(round(seconds / PERIOD_S)):
        clock.advance(PERIOD_S)
        out.append(beam.read().values)
    return out


# ---------------------------------------------------------------------------------------- contract


def test_contract_open_read_write_safe_close_idempotent() -> None:
    clock = VirtualClock()
    beam = BulletBeam(BulletBeamConfig(), clock=clock)
    try:
        with pytest.raises(BackendError):
            beam.read()
        with pytest.raises(BackendError):
            beam.write(volts(1.0))
        beam.open()
        beam.write(volts(3.0))
        clock.advance(PERIOD_S)
        reading = beam.read()
        assert reading.t == pytest.approx(PERIOD_S)
        assert reading.values.shape == (4,)
        with pytest.raises(BackendError):
            beam.write(volts(math.nan))
        beam.write(volts(50.0))
        assert beam.truth["motor_voltage_V"] == 10.0  # the amplifier saturates
        beam.safe()
        beam.safe()
        assert beam.truth["motor_voltage_V"] == 0.0
        cid = beam.physics_client_id
    finally:
        beam.close()
        beam.close()
    assert not p.isConnected(physicsClientId=cid)
    assert beam.physics_client_id == -1
    with pytest.raises(BackendError):
        beam.read()
    beam.open()  # reopening reconnects
    clock.advance(PERIOD_S)
    assert np.isfinite(beam.read().values).all()
    beam.close()


def test_spec_is_the_analytic_beams() -> None:
    clock = VirtualClock()
    analytic = BeamSim(SimBackendConfig(), clock=clock)
    bullet = BulletBeam(BulletBeamConfig(), clock=clock)
    try:
        assert bullet.spec == analytic.spec
        assert set(bullet.truth) >= set(analytic.truth)
    finally:
        bullet.close()


def test_registered_and_lazy() -> None:
    assert BACKENDS["bullet"] == "sim_backends.bullet:create_bullet"
    beam = create_backend("bullet", BulletBeamConfig(), clock=VirtualClock(), seed=1)
    try:
        assert isinstance(beam, BulletBeam)
    finally:
        beam.close()
    code = (
        "import sys, hil.core.backend, hil.config, hil.core.rig, sim_backends.bullet; "
        "sys.exit('pybullet' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=False).returncode == 0


def test_toml_loads_a_bullet_backend() -> None:
    config = load_config(BEAM_BULLET)
    assert isinstance(config.backend, BulletBeamConfig)
    assert config.backend.timestep_s == pytest.approx(0.0025)
    assert config.backend.gui is False


def test_same_seed_same_readings() -> None:
    def readings(beam: BulletBeam, clock: VirtualClock) -> np.ndarray:
        out = []
        for k in range(60):
            beam.write(volts(3.0 * math.sin(0.3 * k)))
            clock.advance(PERIOD_S)
            out.append(beam.read().values)
        return np.array(out)

    a, ca = make(seed=7)
    b, cb = make(seed=7)
    c, cc = make(seed=8)
    try:
        first = readings(a, ca)
        np.testing.assert_array_equal(first, readings(b, cb))
        assert not np.array_equal(first, readings(c, cc))
        a.reset(7)
        np.testing.assert_array_equal(first, readings(a, ca))
    finally:
        a.close()
        b.close()
        c.close()


def test_reset_puts_the_ball_at_the_start() -> None:
    beam, clock = make(quiet(position_m=0.05, angle_deg=3.0))
    try:
        run(beam, clock, 0.5)
        beam.reset()
        truth = beam.truth
        assert truth["ball_position_m"] == pytest.approx(0.05, abs=1e-9)
        assert truth["beam_angle_rad"] == pytest.approx(math.radians(3.0), abs=1e-9)
        assert truth["ball_velocity_m_s"] == pytest.approx(0.0, abs=1e-9)
    finally:
        beam.close()


def test_injected_faults_show_up() -> None:
    beam, clock = make(quiet(position_m=0.05))
    try:
        beam.inject(Fault("offset", "ball_position_m", start_s=0.2, duration_s=0.2, magnitude=0.02))
        beam.inject(Fault("dropout", "beam_angle_rad", start_s=0.3, duration_s=0.1))
        clock.advance(0.25)
        r = beam.read()
        assert "offset" in r.faults
        assert r.values[0] == pytest.approx(beam.truth["ball_position_m"] + 0.02)
        clock.advance(0.1)
        r = beam.read()
        assert math.isnan(r.values[1]) and {"offset", "dropout"} <= r.faults
        clock.advance(0.1)
        r = beam.read()
        assert not r.faults and r.values[0] == pytest.approx(beam.truth["ball_position_m"])
        with pytest.raises(KeyError):
            beam.inject(Fault("offset", "no_such_sensor"))
    finally:
        beam.close()


def test_lockstep_session_from_the_deploy_config() -> None:
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions, Session

    config = load_config(BEAM_BULLET)
    clock = VirtualClock()
    rig = build_rig(config, clock=clock, seed=0, lockstep=True)
    assert isinstance(rig.backend, BulletBeam)
    cid = rig.backend.physics_client_id
    options = RunOptions(seed=0, lockstep=True, resume=False, checkpoints=False, max_ticks=400)
    summary = Session(rig, clock, options).run()
    assert summary["ticks"] == 400
    assert summary["fault"] is None
    assert not p.isConnected(physicsClientId=cid)  # the session closed the rig


# ----------------------------------------------------------------------------------------- physics


@pytest.mark.parametrize("angle_deg", [3.0, -8.0])
def test_tilted_beam_rolls_downhill_at_five_sevenths_g_sin(angle_deg: float) -> None:
    beam, clock = make(quiet(angle_deg=angle_deg))
    try:
        ts, xs = [], []
        for _ in range(8):  # 0.4 s: the ball stays well inside the stops at 8 deg
            clock.advance(PERIOD_S)
            beam.read()
            ts.append(clock.now())
            xs.append(beam.truth["ball_position_m"])
        accel = 2.0 * np.polyfit(ts, xs, 2)[0]
        expected = -(5.0 / 7.0) * G * math.sin(math.radians(angle_deg))
        # 2 %: pybullet's semi-implicit Euler runs one 2.5 ms step ahead of the closed form
        # (x_n = a h^2 n (n + 1) / 2, +0.6 % at 0.4 s) and its contact adds a little compliance;
        # a ball that slid instead of rolling would be 40 % fast, a wrong inertia 10 % or more.
        assert accel == pytest.approx(expected, rel=0.02)
        assert abs(beam.truth["ball_lateral_m"]) < 1e-6  # the groove keeps it on the beam axis
    finally:
        beam.close()


@pytest.mark.parametrize("u", [10.0, -10.0])
def test_bumpers_hold_the_beam_at_20_deg(u: float) -> None:
    beam, clock = make(quiet())
    try:
        beam.write(volts(u))
        run(beam, clock, 2.5)  # 2 rad/s reaches 20 deg in under 0.3 s; then push for 2 s more
        truth = beam.truth
        assert truth["beam_angle_rad"] == pytest.approx(math.copysign(BUMPER_RAD, u), abs=math.radians(0.05))
        assert truth["beam_rate_rad_s"] == pytest.approx(0.0, abs=1e-3)
    finally:
        beam.close()


def test_ball_stops_at_the_end() -> None:
    beam, clock = make(quiet(position_m=0.1, angle_deg=10.0))
    try:
        values = run(beam, clock, 2.0)
        truth = beam.truth
        assert truth["ball_position_m"] == pytest.approx(-END_M, abs=3e-4)
        assert truth["ball_velocity_m_s"] == pytest.approx(0.0, abs=1e-3)
        assert values[-1][2] == 1.0 and values[-1][3] == 0.0  # left contact closed
        assert min(v[0] for v in values) >= -END_M - 1e-3  # never through the stop
    finally:
        beam.close()


def test_beam_rate_follows_the_motor_model() -> None:
    beam, clock = make(quiet())
    try:
        beam.write(volts(5.0))
        clock.advance(0.1)
        beam.read()
        # w(t) = K u (1 - exp(-t / tau)), K = 0.2 rad/s per V, tau = 0.1 s
        assert beam.truth["beam_rate_rad_s"] == pytest.approx(1.0 * (1.0 - math.exp(-1.0)), rel=1e-3)
    finally:
        beam.close()


# ------------------------------------------------------------------------------------- crosscheck


def test_crosscheck_runs_and_returns_numbers(tmp_path: Path) -> None:
    import argparse

    from hil.experiments.beam_crosscheck import add_arguments, run

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        ["--duration", "4", "--summary", str(tmp_path / "s.json"), "--plots", str(tmp_path / "plots")]
    )
    assert run(args) == 0
    import json

    summary = json.loads((tmp_path / "s.json").read_text())
    overall = summary["overall"]
    assert summary["ticks"] == 80
    assert all(math.isfinite(v) for v in overall.values())
    # The two models agree to millimetres (measured: RMS 0.2 mm over 10 s); 3 mm would mean a
    # physics mismatch, not integration detail.
    assert overall["rms_position_m"] < 0.003
    assert overall["max_angle_rad"] < math.radians(0.5)
    assert summary["first_segment"]["ticks"] >= 1
    assert (tmp_path / "plots" / "crosscheck.png").stat().st_size > 0
