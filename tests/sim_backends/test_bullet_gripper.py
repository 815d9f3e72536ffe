"""Tests for sim_backends.bullet.gripper: the backend contract, the analytic gripper's spec, grip
and drop, the scripted experimenter (pulls, mass changes, putting a dropped can back), the crush
overlay, determinism, and lockstep through the whole loop. A leak fixture fails a test that leaves
a pybullet client connected."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pybullet as p
import pytest

from hil.common.errors import BackendError
from hil.config import config_from_dict
from hil.config.bullet import BulletGripperConfig
from hil.config.gripper import DisturbanceConfig, GripperSimConfig
from hil.core.backend import Command, create_backend
from hil.core.clock import VirtualClock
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


# No experimenter: no script, a dropped can stays dropped.
QUIET = DisturbanceConfig(script="none", replace_after_s=math.inf)


def make(seed: int = 0, disturbance: DisturbanceConfig = QUIET) -> tuple[BulletGripper, VirtualClock]:
    clock = VirtualClock()
    rig = BulletGripper(BulletGripperConfig(disturbance=disturbance), clock=clock, seed=seed)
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
        rig, clock = make(seed, DisturbanceConfig())
        try:
            # The "paper" experimenter: its major pull at 3 s, minor pushes and mass changes.
            rig.write(volts(3.0))
            a = run(rig, clock, 4.0)
            rig.write(volts(-1.5))
            return np.array(a + run(rig, clock, 1.0))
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
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions, Session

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


def grip(rig: BulletGripper, clock: VirtualClock, u: float = 3.0, seconds: float = 2.0) -> None:
    """Close at ``u`` until the grip carries the can (the experimenter lets go)."""
    rig.write(volts(u))
    run(rig, clock, seconds)
    assert rig.truth["held_by_experimenter"] == 0.0 and rig.truth["dropped"] == 0.0


def test_a_pull_the_grip_cannot_hold_drops_the_can_and_it_is_put_back() -> None:
    # 3 V grips with ~1.5 N: the grip holds 2 mu F ~ 1.5 N; weight 0.29 N + a 4 N pull is far beyond
    # (the pads' rate strengthening brakes the slide, but not enough to keep the can on the pads).
    rig, clock = make(disturbance=DisturbanceConfig(script="none", pulses=((2.5, 4.0, 0.3),)))
    try:
        grip(rig, clock)
        readings = run(rig, clock, 0.8)  # to 2.8 s: the pull starts at 2.5 s
        slip, dropped = (np.array([r[i] for r in readings]) for i in (0, 5))
        assert slip.max() > 5.0  # the roller saw the can slide out
        assert dropped[-1] == 1.0 and rig.truth["dropped"] == 1.0
        assert rig.truth["grip_force_mN"] == 0.0
        # Past the 0.5 s delay, but still closing at 3 V: the can does not fit, so it stays away.
        run(rig, clock, 1.0)
        assert rig.truth["dropped"] == 1.0 and rig.truth["finger_gap_mm"] < 66.0
        rig.write(volts(-1.5))  # open at 12 mm/s: once the gap fits the can (68 mm) it is put back, held
        back = run(rig, clock, 4.0)
        assert back[0][5] == 1.0 and back[-1][5] == 0.0
        truth = rig.truth
        assert truth["dropped"] == 0.0 and truth["held_by_experimenter"] == 1.0
        assert abs(truth["can_height_mm"]) < 1.0  # back where the experimenter puts it
        grip(rig, clock, seconds=3.0)  # and it can be gripped again
    finally:
        rig.close()


def test_a_pull_the_grip_can_hold_does_not_drop_the_can() -> None:
    rig, clock = make(disturbance=DisturbanceConfig(script="none", pulses=((2.5, 0.6, 0.3),)))
    try:
        grip(rig, clock)
        forces: list[float] = []
        for _ in range(round(1.0 / PERIOD_S)):
            clock.advance(PERIOD_S)
            reading = rig.read().values
            forces.append(abs(rig.truth["disturbance_mN"]))
            assert reading[5] == 0.0
        assert max(forces) > 500.0  # the pull did act on the can
        assert rig.truth["dropped"] == 0.0
        assert abs(rig.truth["can_height_mm"]) < 2.0
    finally:
        rig.close()


def test_scripted_mass_changes_show_in_truth_and_the_dynamics() -> None:
    rig, clock = make(disturbance=DisturbanceConfig(script="none", mass_changes=((2.5, 35.0), (3.5, 10.0))))
    try:
        grip(rig, clock)
        assert rig.truth["extra_mass_g"] == 0.0
        run(rig, clock, 0.6)  # to 2.6 s
        assert rig.truth["extra_mass_g"] == 35.0 and rig.truth["mass_g"] == 65.0
        cid = rig.physics_client_id
        assert p.getDynamicsInfo(rig._can, -1, physicsClientId=cid)[0] == pytest.approx(0.065)
        run(rig, clock, 1.0)  # to 3.6 s
        assert rig.truth["extra_mass_g"] == 10.0
        assert p.getDynamicsInfo(rig._can, -1, physicsClientId=cid)[0] == pytest.approx(0.040)
        assert rig.truth["dropped"] == 0.0
    finally:
        rig.close()


def test_squeezing_at_full_voltage_presses_the_crush_button_and_deforms_the_can() -> None:
    rig, clock = make()
    try:
        rig.write(volts(3.0))
        calm = run(rig, clock, 2.0)
        assert not any(r[4] for r in calm)  # 1.5 N is below the 2 N crush force
        assert rig.truth["crush_deformation_mm"] == 0.0
        rig.write(volts(5.0))  # stall force 2500 mN > crush force 2000 mN
        hard = run(rig, clock, 1.5)
        button = np.array([r[4] for r in hard])
        assert button.any() and button[-1] == 1.0  # the force stays above the crush force
        truth = rig.truth
        # Hardening: the yield reaches the measured force at d = (F - 2000) / 200 mm.
        assert 1.0 < truth["crush_deformation_mm"] <= (truth["grip_force_mN"] - 2000.0) / 200.0 + 1e-9
        assert truth["can_width_mm"] == pytest.approx(66.0 - truth["crush_deformation_mm"])
        before = truth["crush_deformation_mm"]
        rig.write(volts(-1.5))  # release: the deformation stays, the button is released
        after = run(rig, clock, 0.5)
        assert after[-1][4] == 0.0
        assert rig.truth["crush_deformation_mm"] == before
    finally:
        rig.close()


def test_the_crush_button_reads_one_when_the_wall_yielded_since_the_last_sample() -> None:
    # The force falls back below the crush force within one sample: only the deformation shows it.
    rig, clock = make()
    try:
        grip(rig, clock)
        rig._deform = 0.0
        rig._force = 1500.0
        rig._deform_sampled = 0.0
        clock.advance(PERIOD_S)
        assert rig.read().values[4] == 0.0
        rig._deform += 0.1  # what the yield step does when the force exceeded the yield force
        assert rig._sample().values[4] == 1.0
        assert rig._sample().values[4] == 0.0  # no growth since the previous sample
    finally:
        rig.close()


def test_same_seed_same_script_and_a_pinned_script_survives_a_new_seed() -> None:
    def truths(seed: int, script_seed: int | None) -> list[tuple[float, float]]:
        rig, _clock = make(seed, DisturbanceConfig(seed=script_seed))
        try:
            return rig.experimenter.events(30.0)[0]
        finally:
            rig.close()

    assert truths(1, None) == truths(1, None)
    assert truths(1, None) != truths(2, None)
    assert truths(1, 7) == truths(2, 7)
