"""Tests for sim_backends.bullet.gripper: the backend contract, the analytic gripper's spec, grip
and drop, determinism, and lockstep through the whole loop. A leak fixture fails a test that leaves
a pybullet client connected."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pybullet as p
import pytest

from hil.backend import Command, create_backend
from hil.clock import VirtualClock
from hil.config import config_from_dict
from hil.config_bullet import BulletGripperConfig
from hil.config_gripper import GripperSimConfig
from hil.errors import BackendError
from sim_backends.bullet.gripper import BulletGripper
from sim_backends.gripper import GripperSim

PERIOD_S = 0.017
DICT = {"rig": {"id": "g", "kind": "gripper"}, "backend": {"kind": "bullet", "model": "gripper"}}


@pytest.fixture(autouse=True)
def no_leaked_clients() -> Iterator[None]:
    yield
    leaked = [cid for cid in range(32) if p.isConnected(physicsClientId=cid)]
    for cid in leaked:
        p.disconnect(physicsClientId=cid)
    assert not leaked, f"test left pybullet clients connected: {leaked}"


def make(seed: int = 0) -> tuple[BulletGripper, VirtualClock]:
    clock = VirtualClock()
    rig = BulletGripper(BulletGripperConfig(), clock=clock, seed=seed)
    rig.open()
    return rig, clock


def volts(u: float) -> Command:
    return Command(np.array([u]))


def run(rig: BulletGripper, clock: VirtualClock, seconds: float) -> list[np.ndarray]:
    out = []
    for _ in range(round(seconds / PERIOD_S)):
        clock.advance(PERIOD_S)
        out.append(rig.read().values)
    return out


def test_contract_open_read_write_close_idempotent() -> None:
    clock = VirtualClock()
    rig = BulletGripper(BulletGripperConfig(), clock=clock)
    with pytest.raises(BackendError):
        rig.read()
    with pytest.raises(BackendError):
        rig.write(volts(1.0))
    rig.open()
    rig.open()
    clock.advance(PERIOD_S)
    assert rig.read().values.shape == (6,)
    rig.write(volts(99.0))
    assert rig.truth["motor_voltage_V"] == 5.0
    with pytest.raises(BackendError):
        rig.write(volts(float("nan")))
    rig.close()
    rig.close()
    assert rig.physics_client_id == -1
    with pytest.raises(BackendError):
        rig.read()
    rig.open()  # reconnects
    clock.advance(PERIOD_S)
    rig.read()
    rig.close()


def test_spec_is_the_analytic_grippers() -> None:
    rig, _ = make()
    try:
        assert rig.spec == GripperSim(GripperSimConfig(), clock=VirtualClock()).spec
    finally:
        rig.close()


def test_closing_grips_the_can_and_opening_drops_it() -> None:
    rig, clock = make()
    try:
        rig.write(volts(3.0))
        readings = run(rig, clock, 2.5)
        force, gap, contact, dropped = (np.array([r[i] for r in readings]) for i in (1, 2, 3, 5))
        assert force[0] == pytest.approx(0.0, abs=20.0) and gap[0] > 85.0
        assert 1300.0 < force[-1] < 1900.0  # the 3 V stall force, 1500 mN, plus the approach overshoot
        assert contact[-1] == 1.0 and not dropped.any()
        assert rig.truth["held_by_experimenter"] == 0.0  # the grip carries the can
        rig.set_extra_mass_g(40.0)
        run(rig, clock, 0.5)
        assert rig.truth["extra_mass_g"] == 40.0
        assert abs(rig.truth["can_height_mm"]) < 1.0  # held, not slipping out
        rig.write(volts(-1.5))
        after = run(rig, clock, 1.0)
        assert after[-1][5] == 1.0 and after[-1][3] == 0.0
        assert after[-1][1] < 30.0 and after[-1][4] == 0.0
    finally:
        rig.close()


def test_same_seed_same_readings() -> None:
    def trace(seed: int) -> np.ndarray:
        rig, clock = make(seed)
        try:
            rig.write(volts(3.0))
            a = run(rig, clock, 1.5)
            rig.write(volts(-1.5))
            return np.array(a + run(rig, clock, 0.5))
        finally:
            rig.close()

    a, b, c = trace(3), trace(3), trace(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_create_bullet_dispatches_on_model() -> None:
    config = config_from_dict(DICT)
    config.validate()
    assert isinstance(config.backend, BulletGripperConfig)
    rig = create_backend("bullet", config.backend, clock=VirtualClock(), seed=0)
    try:
        assert isinstance(rig, BulletGripper)
    finally:
        rig.close()


def test_lockstep_session_from_a_config_dict() -> None:
    from hil.rig import build_rig
    from hil.session import RunOptions, Session

    config = config_from_dict(DICT)
    config.validate()
    clock = VirtualClock()
    rig = build_rig(config, clock=clock, seed=0, lockstep=True)
    assert isinstance(rig.backend, BulletGripper)
    cid = rig.backend.physics_client_id
    options = RunOptions(seed=0, lockstep=True, resume=False, checkpoints=False, max_ticks=300)
    summary = Session(rig, clock, options).run()
    assert summary["ticks"] == 300
    assert summary["fault"] is None
    assert not p.isConnected(physicsClientId=cid)
