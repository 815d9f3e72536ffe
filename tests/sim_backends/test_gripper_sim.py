"""Tests for sim_backends.gripper: drive, contact, slip and drop, crushing, sensors, the experimenter,
faults and the backend contract.

Time is injected: every test drives the simulator with a VirtualClock (advance, then read/write).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import subprocess
import sys

import numpy as np
import pytest

from hil.common.errors import BackendError, ConfigError
from hil.config.gripper import (
    DisturbanceConfig,
    GripperInitial,
    GripperNoise,
    GripperPhysics,
    GripperSimConfig,
)
from hil.config.tomlconf import build
from hil.core.backend import Command, Fault, Reading, create_backend
from hil.core.clock import VirtualClock
from sim_backends.gripper import SENSOR_NAMES, GripperSim

PERIOD_S = 0.017
KV_MM_S_PER_V = 8.0  # documented closing speed per volt
TAU_S = 0.05
K_MN_PER_MM = 500.0  # documented contact stiffness, both contacts
STALL_MN_PER_V = 500.0
CAN_MM = 66.0
CRUSH_MN = 2000.0
HARDENING_MN_PER_MM = 200.0
G = 9.81
SLIP, FORCE, GAP, CONTACT, CRUSH, DROPPED = range(6)

QUIET_NOISE = GripperNoise(slip_sigma_mm_s=0.0, force_sigma_mN=0.0, gap_sigma_mm=0.0)
NO_EXPERIMENTER = DisturbanceConfig(script="none", replace_after_s=math.inf)


def quiet_config(
    *,
    gap_mm: float = 67.0,
    disturbance: DisturbanceConfig = NO_EXPERIMENTER,
    noise: GripperNoise = QUIET_NOISE,
    **kwargs: object,
) -> GripperSimConfig:
    """Noise off (quantisation kept), no experimenter, fingers 1 mm short of the can."""
    return GripperSimConfig(
        noise=noise,
        disturbance=disturbance,
        initial=GripperInitial(gap_mm=gap_mm),
        **kwargs,  # type: ignore[arg-type]
    )


def make_sim(config: GripperSimConfig, seed: int = 0) -> tuple[GripperSim, VirtualClock]:
    clock = VirtualClock()
    sim = GripperSim(config, clock=clock, seed=seed)
    sim.open()
    return sim, clock


def volts(u: float, enable: bool = True) -> Command:
    return Command(np.array([u]), enable=enable)


def run(
    sim: GripperSim, clock: VirtualClock, seconds: float, dt: float = PERIOD_S
) -> tuple[list[Reading], list[dict[str, float]]]:
    """Read every ``dt`` for ``seconds``: the readings and the truth at each."""
    readings, truths = [], []
    for _ in range(round(seconds / dt)):
        clock.advance(dt)
        readings.append(sim.read())
        truths.append(sim.truth)
    return readings, truths


def grip(sim: GripperSim, clock: VirtualClock, hold_V: float) -> None:
    """Close fast to 5 mm short of the can (the drive coasts ~2 mm from full speed), then at
    ``hold_V`` (stall force ~ 500 mN/V) until the drive has stalled."""
    sim.write(volts(5.0))
    for _ in range(10000):
        if sim.truth["finger_gap_mm"] <= sim.truth["can_width_mm"] + 5.0:
            break
        clock.advance(0.001)
        sim.read()
    sim.write(volts(hold_V))
    run(sim, clock, 2.0)


def is_multiple(values: np.ndarray, quantum: float) -> bool:
    steps = values / quantum
    return bool(np.max(np.abs(steps - np.round(steps))) < 1e-6)


# ---------------------------------------------------------------------- finger drive


def test_free_closing_follows_the_first_order_motor_exactly() -> None:
    sim, clock = make_sim(quiet_config(gap_mm=90.0))
    sim.write(volts(2.0))
    v_ss = KV_MM_S_PER_V * 2.0  # 16 mm/s
    for t in (0.1, 0.5, 1.0):
        clock.advance(t - clock.now())
        sim.read()
        travel = v_ss * (t - TAU_S * (1.0 - math.exp(-t / TAU_S)))
        assert sim.truth["finger_gap_mm"] == pytest.approx(90.0 - travel, abs=1e-9)
        assert sim.truth["finger_speed_mm_s"] == pytest.approx(v_ss * (1.0 - math.exp(-t / TAU_S)), abs=1e-9)
    # Well after the transient the gap shrinks at the steady speed.
    _, truths = run(sim, clock, 0.2)
    rate = (truths[0]["finger_gap_mm"] - truths[-1]["finger_gap_mm"]) / (truths[-1]["t"] - truths[0]["t"])
    assert rate == pytest.approx(v_ss, rel=1e-6)
    assert truths[-1]["grip_force_mN"] == 0.0  # still short of the can


def test_zero_volts_stops_the_fingers_and_holds_the_gap() -> None:
    sim, clock = make_sim(quiet_config(gap_mm=90.0))
    sim.write(volts(3.0))
    run(sim, clock, 0.3)
    gap0, speed0 = sim.truth["finger_gap_mm"], sim.truth["finger_speed_mm_s"]
    sim.write(volts(0.0))
    run(sim, clock, 1.0)
    # The drive coasts to a stop on its time constant: speed * tau further, then holds.
    assert sim.truth["finger_gap_mm"] == pytest.approx(gap0 - speed0 * TAU_S, abs=1e-6)
    held = sim.truth["finger_gap_mm"]
    run(sim, clock, 5.0)
    assert sim.truth["finger_gap_mm"] == pytest.approx(held, abs=1e-8)  # the last e^-20 of the coast
    assert abs(sim.truth["finger_speed_mm_s"]) < 1e-9


def test_zero_volts_holds_the_grip_force() -> None:
    sim, clock = make_sim(quiet_config())
    grip(sim, clock, 2.0)
    sim.write(volts(0.0))
    run(sim, clock, 0.5)  # let the drive settle
    force = sim.truth["grip_force_mN"]
    assert force > 900.0
    _, truths = run(sim, clock, 5.0)
    assert all(tr["grip_force_mN"] == pytest.approx(force, abs=1e-9) for tr in truths)


def test_negative_voltage_opens_to_the_end_stop() -> None:
    sim, clock = make_sim(quiet_config(gap_mm=70.0))
    sim.write(volts(-1.5))
    _, truths = run(sim, clock, 0.5)
    t1, t2 = truths[-10], truths[-1]
    rate = (t2["finger_gap_mm"] - t1["finger_gap_mm"]) / (t2["t"] - t1["t"])
    assert rate == pytest.approx(KV_MM_S_PER_V * 1.5, rel=1e-3)  # opens at 12 mm/s
    run(sim, clock, 2.0)
    assert sim.truth["finger_gap_mm"] == 90.0
    assert sim.truth["finger_speed_mm_s"] == 0.0


def test_voltage_is_clamped_to_the_amplifier_range() -> None:
    sim, _ = make_sim(quiet_config())
    sim.write(volts(12.0))
    assert sim.truth["motor_voltage_V"] == 5.0
    sim.write(volts(-9.0))
    assert sim.truth["motor_voltage_V"] == -1.5


# ---------------------------------------------------------------------- contact


def test_force_grows_with_squeeze_at_the_documented_stiffness() -> None:
    sim, clock = make_sim(quiet_config())
    sim.write(volts(3.5))  # stalls at 1750 mN: elastic all the way
    readings, truths = run(sim, clock, 1.5, dt=0.005)
    touching = [(r, tr) for r, tr in zip(readings, truths, strict=True) if tr["finger_gap_mm"] < CAN_MM]
    assert len(touching) > 100
    for r, tr in touching:
        expected = K_MN_PER_MM * (CAN_MM - tr["finger_gap_mm"])
        assert tr["grip_force_mN"] == pytest.approx(expected, abs=1e-6)
        assert abs(r.values[FORCE] - expected) <= 1.0 + 1e-9  # 2 mN resolution
        assert r.values[CONTACT] == 1.0
    assert max(tr["grip_force_mN"] for _, tr in touching) > 1700.0
    for r, tr in zip(readings, truths, strict=True):
        if tr["finger_gap_mm"] > CAN_MM:
            assert r.values[FORCE] == 0.0
            assert r.values[CONTACT] == 0.0
    # Held statically (2 mu F far above the can's weight): the roller does not turn.
    assert all(r.values[SLIP] == 0.0 for r in readings)
    assert all(tr["slip_velocity_mm_s"] == 0.0 for tr in truths)
    assert sim.truth["crush_deformation_mm"] == 0.0


@pytest.mark.parametrize("u", [1.5, 3.0])
def test_a_constant_voltage_stalls_at_its_force(u: float) -> None:
    sim, clock = make_sim(quiet_config(gap_mm=90.0))
    sim.write(volts(u))
    run(sim, clock, 5.0)
    stall = STALL_MN_PER_V * u
    assert stall <= sim.truth["grip_force_mN"] <= 1.06 * stall  # the approach overshoots a little
    assert sim.truth["finger_speed_mm_s"] == pytest.approx(0.0, abs=1e-9)


def test_experimenter_lets_go_only_once_the_grip_carries_the_can() -> None:
    sim, clock = make_sim(quiet_config())
    sim.write(volts(0.5))  # stalls at ~250 mN: 2 mu F < 294 mN, the weight of the empty can
    readings, _ = run(sim, clock, 3.0)
    assert sim.truth["grip_force_mN"] > 0.0
    assert sim.truth["held_by_experimenter"] == 1.0
    assert sim.truth["slid_mm"] == 0.0
    assert all(r.values[SLIP] == 0.0 and r.values[DROPPED] == 0.0 for r in readings)
    sim.write(volts(1.0))
    run(sim, clock, 1.0)
    assert sim.truth["held_by_experimenter"] == 0.0
    assert sim.truth["slid_mm"] == 0.0


# ---------------------------------------------------------------------- slip and drop


def _light_grip_then_heavy(noise: GripperNoise = QUIET_NOISE) -> tuple[GripperSim, VirtualClock]:
    dist = DisturbanceConfig(script="none", replace_after_s=math.inf, mass_changes=((2.0, 20.0),))
    sim, clock = make_sim(quiet_config(disturbance=dist, noise=noise))
    sim.write(volts(0.8))  # ~ 420 mN: carries the empty can (294 mN), not 50 g (490 mN)
    return sim, clock


def test_a_light_grip_under_a_heavy_can_slips_and_drops() -> None:
    sim, clock = _light_grip_then_heavy()
    readings, truths = run(sim, clock, 1.9)
    assert truths[-1]["held_by_experimenter"] == 0.0
    assert all(r.values[SLIP] == 0.0 for r in readings)
    readings, truths = run(sim, clock, 2.0)
    slipping = [r.values[SLIP] for r, tr in zip(readings, truths, strict=True) if tr["dropped"] == 0.0]
    assert max(slipping) > 10.0
    slips = np.array([r.values[SLIP] for r in readings])
    assert is_multiple(slips, 0.5)
    assert np.max(slips) <= 80.0
    # The mean slip speed the roller reports matches the can's travel.
    dropped_at = next(i for i, tr in enumerate(truths) if tr["dropped"] == 1.0)
    assert dropped_at > 0
    assert np.max(slips) < 80.0  # a slow slip: within the sensor's range
    measured_mm = sum(r.values[SLIP] for r in readings[: dropped_at + 1]) * PERIOD_S
    assert measured_mm == pytest.approx(40.0, rel=0.02)
    assert truths[dropped_at - 1]["slid_mm"] < 40.0
    after = readings[dropped_at:]
    assert len(after) > 20
    for r in after:
        assert r.values[DROPPED] == 1.0
        assert r.values[FORCE] == 0.0
        assert r.values[CONTACT] == 0.0
    assert sim.truth["grip_force_mN"] == 0.0
    # The fingers, still driven, close on nothing: the force stays 0 however far they go.
    run(sim, clock, 5.0)
    assert sim.truth["finger_gap_mm"] < 30.0
    assert sim.read().values[FORCE] == 0.0


def test_after_a_drop_the_force_reads_only_the_noise_floor() -> None:
    sim, clock = _light_grip_then_heavy(noise=GripperNoise())
    run(sim, clock, 4.0)
    assert sim.truth["dropped"] == 1.0
    readings, _ = run(sim, clock, 5.0)
    force = np.array([r.values[FORCE] for r in readings])
    assert np.all(force >= 0.0)
    assert np.max(force) <= 6 * 5.0
    assert np.mean(force == 0.0) > 0.4  # negative noise is clipped to 0
    assert np.all([r.values[DROPPED] == 1.0 for r in readings])


def test_opening_the_fingers_drops_the_can_within_a_tenth_of_a_second() -> None:
    sim, clock = make_sim(quiet_config())
    grip(sim, clock, 2.0)
    sim.write(volts(-1.5))
    readings, truths = run(sim, clock, 1.0, dt=0.001)
    released = next(i for i, tr in enumerate(truths) if tr["grip_force_mN"] == 0.0)
    dropped = next(i for i, tr in enumerate(truths) if tr["dropped"] == 1.0)
    # Free fall through the 40 mm pads: sqrt(2 * 0.040 / 9.81) = 90 ms (the grip fades just before).
    assert 0.06 <= (dropped - released) * 0.001 <= 0.1
    slips = np.array([r.values[SLIP] for r in readings])
    assert np.max(slips) == 80.0  # the falling can drives the roller past its range: clipped


def test_a_slipping_can_stops_when_the_grip_tightens() -> None:
    dist = DisturbanceConfig(script="none", replace_after_s=math.inf, mass_changes=((2.0, 40.0),))
    sim, clock = make_sim(quiet_config(disturbance=dist))
    sim.write(volts(0.8))
    run(sim, clock, 2.0)
    readings, _ = run(sim, clock, 0.1)
    assert readings[-1].values[SLIP] > 0.0
    sim.write(volts(4.0))  # the learner's reaction: grip harder
    readings, _ = run(sim, clock, 1.0)
    assert sim.truth["dropped"] == 0.0
    assert readings[-1].values[SLIP] == 0.0
    assert 0.0 < sim.truth["slid_mm"] < 40.0


# ---------------------------------------------------------------------- crushing


def test_crushing_presses_the_button_and_deforms_the_can_for_good() -> None:
    # The experimenter puts the (same, crushed) can back once it has fallen out of the opened fingers.
    sim, clock = make_sim(quiet_config(disturbance=DisturbanceConfig(script="none", replace_after_s=0.2)))
    sim.write(volts(5.0))  # stalls at 2500 mN, beyond the 2000 mN crush force
    readings, truths = run(sim, clock, 4.0)
    for r, tr in zip(readings, truths, strict=True):
        if tr["grip_force_mN"] < CRUSH_MN and tr["crush_deformation_mm"] == 0.0:
            assert r.values[CRUSH] == 0.0
    assert any(r.values[CRUSH] == 1.0 for r in readings)
    deformation = sim.truth["crush_deformation_mm"]
    expected = (2500.0 - CRUSH_MN) / HARDENING_MN_PER_MM  # the wall hardens until the drive stalls
    assert deformation == pytest.approx(expected, rel=1e-3)
    assert sim.truth["can_width_mm"] == pytest.approx(CAN_MM - deformation)
    assert readings[-1].values[FORCE] == 2500.0  # the sensor's full scale
    assert readings[-1].values[CRUSH] == 1.0  # the force still exceeds the crush force
    # Open: the button is released, the can falls out and is put back; the deformation stays.
    sim.write(volts(-1.5))
    readings, _ = run(sim, clock, 1.0)
    assert any(r.values[DROPPED] == 1.0 for r in readings)
    assert readings[-1].values[DROPPED] == 0.0
    assert readings[-1].values[CRUSH] == 0.0
    assert readings[-1].values[CONTACT] == 0.0
    assert sim.truth["crush_deformation_mm"] == deformation
    # Close again gently: the fingers meet the crushed can at a smaller gap.
    sim.write(volts(1.0))
    readings, _ = run(sim, clock, 3.0, dt=0.002)
    first = next(r for r in readings if r.values[CONTACT] == 1.0)
    assert first.values[GAP] == pytest.approx(CAN_MM - deformation, abs=0.03)
    assert first.values[GAP] < CAN_MM - 2.0
    assert readings[-1].values[CRUSH] == 0.0  # ~520 mN: no crushing now
    assert sim.truth["crush_deformation_mm"] == deformation
    # A reset brings a fresh can.
    sim.reset()
    assert sim.truth["can_width_mm"] == CAN_MM
    assert sim.truth["crush_deformation_mm"] == 0.0


def test_crush_button_is_pressed_while_the_deformation_grows() -> None:
    physics = GripperPhysics(crush_hardening_mN_per_mm=0.0)  # perfectly plastic: force stays at 2000
    sim, clock = make_sim(quiet_config(physics=physics))
    sim.write(volts(5.0))
    readings, truths = run(sim, clock, 0.6)
    growing = [
        r
        for r, a, b in zip(readings[1:], truths, truths[1:], strict=False)
        if b["crush_deformation_mm"] > a["crush_deformation_mm"]
    ]
    assert growing
    assert all(r.values[CRUSH] == 1.0 for r in growing)
    assert all(tr["grip_force_mN"] <= CRUSH_MN + 1e-6 for tr in truths)  # the wall gives way


# ---------------------------------------------------------------------- sensor models


def test_force_sensor_noise_resolution_and_range() -> None:
    sim, clock = make_sim(quiet_config(noise=GripperNoise()), seed=4)
    grip(sim, clock, 2.0)
    sim.write(volts(0.0))
    run(sim, clock, 0.5)
    true_force = sim.truth["grip_force_mN"]
    readings, _ = run(sim, clock, 5000 * PERIOD_S)
    force = np.array([r.values[FORCE] for r in readings])
    assert is_multiple(force, 2.0)
    assert np.mean(force) == pytest.approx(true_force, abs=0.5)
    assert np.std(force) == pytest.approx(5.0, rel=0.08)
    assert len(np.unique(force)) > 8
    # At the drive's full stall force (2500 mN) plus noise the reading clips at full scale.
    sim.write(volts(5.0))
    run(sim, clock, 2.0)
    readings, _ = run(sim, clock, 2.0)
    force = np.array([r.values[FORCE] for r in readings])
    assert np.max(force) == 2500.0
    assert np.mean(force == 2500.0) > 0.4
    assert is_multiple(force, 2.0)


def test_gap_sensor_resolution() -> None:
    sim, clock = make_sim(quiet_config(noise=GripperNoise(), gap_mm=80.0))
    sim.write(volts(1.0))
    readings, truths = run(sim, clock, 1.0)
    gaps = np.array([r.values[GAP] for r in readings])
    truth = np.array([tr["finger_gap_mm"] for tr in truths])
    assert is_multiple(gaps, 0.01)
    assert np.max(np.abs(gaps - truth)) < 6 * 0.02 + 0.005


def test_slip_sensor_reads_mean_speed_quantised_with_jitter() -> None:
    sim, clock = _light_grip_then_heavy(noise=GripperNoise())
    run(sim, clock, 2.0)
    readings, truths = run(sim, clock, 0.5)
    slips = np.array([r.values[SLIP] for r in readings])
    assert is_multiple(slips, 0.5)
    assert np.all((slips >= 0.0) & (slips <= 80.0))
    moving = [
        (r, a, b) for r, a, b in zip(readings[1:], truths, truths[1:], strict=False) if b["dropped"] == 0.0
    ]
    assert len(moving) > 5
    for r, a, b in moving:
        mean_speed = abs(b["slid_mm"] - a["slid_mm"]) / PERIOD_S
        assert abs(r.values[SLIP] - min(mean_speed, 80.0)) <= 0.25 + 6 * 0.3


# ---------------------------------------------------------------------- the force-sensor failure


def test_force_offset_failure_adds_200_mN_from_its_start_only() -> None:
    base = quiet_config(noise=GripperNoise())
    failing = dataclasses.replace(base, force_offset_mN=200.0, force_offset_from_s=5.5)
    a, clock_a = make_sim(base, seed=9)
    b, clock_b = make_sim(failing, seed=9)
    a.write(volts(2.0))
    b.write(volts(2.0))
    ra, ta = run(a, clock_a, 8.0)
    rb, tb = run(b, clock_b, 8.0)
    assert ta == tb  # the physics is untouched: only the reading lies
    n_after = 0
    for x, y in zip(ra, rb, strict=True):
        diff = y.values[FORCE] - x.values[FORCE]
        if x.t < 5.5:
            assert diff == 0.0
        else:
            n_after += 1
            assert diff == pytest.approx(200.0, abs=1e-9)
        assert np.array_equal(np.delete(x.values, FORCE), np.delete(y.values, FORCE))
    assert n_after > 140


# ---------------------------------------------------------------------- the experimenter


def test_paper_script_pattern() -> None:
    sim, _ = make_sim(GripperSimConfig(disturbance=DisturbanceConfig(seed=3)))
    masses, pulses = sim.experimenter.events(60.0)
    assert 8 <= len(masses) <= 12  # every 5-7 s
    assert all(0.0 <= m <= 40.0 and m % 5.0 == 0.0 for _, m in masses)
    times = [t for t, _ in masses]
    assert all(5.0 <= b - a <= 7.0 for a, b in zip([0.0, *times], times, strict=False))
    assert len({m for _, m in masses}) > 2
    majors = [p for p in pulses if abs(p[1]) >= 1.0]
    assert [round(p[0], 9) for p in majors] == [3.0, 13.0, 23.0, 33.0, 43.0, 53.0]
    assert all(1.26 <= p[1] <= 1.54 and p[2] == 0.25 for p in majors)
    minors = [p for p in pulses if abs(p[1]) < 1.0]
    assert len(minors) > 20
    assert all(0.2 <= abs(p[1]) <= 0.7 and 0.1 <= p[2] <= 0.3 for p in minors)
    assert any(p[1] < 0 for p in minors) and any(p[1] > 0 for p in minors)
    starts = sorted(p[0] for p in pulses)
    assert max(b - a for a, b in itertools.pairwise(starts)) <= 2.0 + 1.5  # 1-2 s, wider around majors


def _script_run(seed: int, script_seed: int | None = None, seconds: float = 20.0) -> list[dict[str, float]]:
    sim, clock = make_sim(GripperSimConfig(disturbance=DisturbanceConfig(seed=script_seed)), seed=seed)
    truths = []
    for k in range(round(seconds / PERIOD_S)):
        sim.write(volts(2.5 + 1.5 * math.sin(0.05 * k)))
        clock.advance(PERIOD_S)
        sim.read()
        truths.append(sim.truth)
    return truths


def test_paper_script_is_repeatable() -> None:
    a, b = _script_run(5), _script_run(5)
    assert a == b
    assert max(tr["extra_mass_g"] for tr in a) > 0.0  # mass changes were played
    assert any(tr["disturbance_mN"] != 0.0 for tr in a)  # and pulls
    assert a != _script_run(6)


def test_pinned_script_seed_replays_the_experimenter_under_other_noise() -> None:
    def events(backend_seed: int, script_seed: int | None) -> tuple[list, list]:
        sim, _ = make_sim(
            GripperSimConfig(disturbance=DisturbanceConfig(seed=script_seed)), seed=backend_seed
        )
        return sim.experimenter.events(30.0)

    assert events(1, 7) == events(2, 7)
    assert events(1, None) != events(2, None)


@pytest.mark.parametrize("seed", range(4))
def test_a_firm_grip_survives_the_paper_script_and_a_weak_one_does_not(seed: int) -> None:
    sim, clock = make_sim(GripperSimConfig(), seed=seed)
    grip(sim, clock, 3.0)  # ~1560 mN
    assert 1450.0 < sim.truth["grip_force_mN"] < 1650.0
    readings, truths = run(sim, clock, 40.0)
    assert all(tr["dropped"] == 0.0 for tr in truths)
    assert max(tr["extra_mass_g"] for tr in truths) >= 20.0
    # The major pull at 3 s made the can slip (and the grip caught it).
    around_major = [
        r.values[SLIP] for r, tr in zip(readings, truths, strict=True) if 3.0 <= tr["trial_time_s"] <= 3.5
    ]
    assert max(around_major) > 5.0
    assert 0.0 < sim.truth["slid_mm"] < 40.0

    weak, clock_w = make_sim(GripperSimConfig(), seed=seed)
    grip(weak, clock_w, 0.6)  # ~310 mN: carries the empty can and no more
    assert 290.0 < weak.truth["grip_force_mN"] < 330.0
    _, truths = run(weak, clock_w, 20.0)
    assert any(tr["dropped"] == 1.0 for tr in truths)


def test_dropped_can_is_put_back_after_the_delay_once_the_fingers_are_open() -> None:
    dist = DisturbanceConfig(script="none", replace_after_s=0.5, mass_changes=((1.0, 40.0),))
    sim, clock = make_sim(quiet_config(disturbance=dist))
    sim.write(volts(0.8))
    _, truths = run(sim, clock, 3.0, dt=0.001)
    t_drop = next(tr["trial_time_s"] for tr in truths if tr["dropped"] == 1.0)
    # The fingers kept closing: at 0.5 s after the drop the can no longer fits between them.
    assert sim.truth["dropped"] == 1.0
    assert sim.truth["finger_gap_mm"] < CAN_MM
    sim.write(volts(-1.5))
    _, truths = run(sim, clock, 3.0, dt=0.001)
    back = next(i for i, tr in enumerate(truths) if tr["dropped"] == 0.0)
    assert truths[back]["trial_time_s"] - t_drop > 0.5
    assert truths[back]["finger_gap_mm"] >= CAN_MM + 2.0
    assert truths[back - 1]["finger_gap_mm"] < CAN_MM + 2.0 + 0.02
    assert truths[back]["held_by_experimenter"] == 1.0
    assert truths[back]["slid_mm"] == 0.0
    # Re-grasp: the experimenter lets go once the grip carries the can (still 70 g).
    sim.write(volts(2.0))
    run(sim, clock, 3.0)
    assert sim.truth["held_by_experimenter"] == 0.0
    assert sim.truth["dropped"] == 0.0
    assert sim.read().values[FORCE] > 900.0


def test_dropped_can_with_open_fingers_is_put_back_after_exactly_the_delay() -> None:
    dist = DisturbanceConfig(script="none", replace_after_s=0.5, mass_changes=((1.0, 40.0),))
    sim, clock = make_sim(quiet_config(disturbance=dist))
    sim.write(volts(0.8))
    for _ in range(3000):
        clock.advance(0.001)
        sim.read()
        if sim.truth["dropped"] == 1.0:
            break
    assert sim.truth["dropped"] == 1.0
    t_drop = sim.truth["trial_time_s"]
    sim.write(volts(-1.5))  # opens at 12 mm/s: wide enough well before the 0.5 s are up
    _, truths = run(sim, clock, 1.0, dt=0.001)
    back = next(tr for tr in truths if tr["dropped"] == 0.0)
    assert back["trial_time_s"] - t_drop == pytest.approx(0.5, abs=0.0015)
    assert back["finger_gap_mm"] > CAN_MM + 2.0 + 1.0


def test_can_absent_at_start_is_put_in_when_the_fingers_are_open() -> None:
    cfg = dataclasses.replace(
        quiet_config(gap_mm=90.0, disturbance=DisturbanceConfig(script="none", replace_after_s=0.5)),
        initial=GripperInitial(gap_mm=90.0, can_present=False),
    )
    sim, clock = make_sim(cfg)
    readings, _ = run(sim, clock, 0.49)
    assert all(r.values[DROPPED] == 1.0 for r in readings)
    readings, _ = run(sim, clock, 0.1)
    assert readings[-1].values[DROPPED] == 0.0
    assert sim.truth["held_by_experimenter"] == 1.0


# ---------------------------------------------------------------------- time, determinism


def test_physics_does_not_depend_on_read_cadence() -> None:
    finals = []
    for dt in (0.017, 0.001):
        sim, clock = make_sim(GripperSimConfig(), seed=2)
        sim.write(volts(3.0))
        run(sim, clock, 5.1, dt=dt)
        finals.append(sim.truth)
    a, b = finals
    for key in ("finger_gap_mm", "grip_force_mN", "slid_mm", "extra_mass_g", "dropped"):
        assert b[key] == pytest.approx(a[key], rel=1e-6, abs=1e-6), key
    assert a["slid_mm"] > 0.0  # the major pull at 3 s really moved the can


def test_command_acts_only_from_the_time_it_is_written() -> None:
    cfg = quiet_config(gap_mm=90.0)
    held, clock_a = make_sim(cfg)
    ref, clock_b = make_sim(cfg)
    clock_a.advance(0.05)
    clock_b.advance(0.05)
    held.write(volts(5.0))  # integrates [0, 0.05) with 0 V first
    ref.read()
    assert held.truth["finger_gap_mm"] == ref.truth["finger_gap_mm"] == 90.0
    clock_a.advance(0.05)
    held.read()
    travel = 40.0 * (0.05 - TAU_S * (1.0 - math.exp(-0.05 / TAU_S)))
    assert held.truth["finger_gap_mm"] == pytest.approx(90.0 - travel, abs=1e-9)


def test_read_without_time_passing_does_not_move_the_physics() -> None:
    sim, clock = make_sim(GripperSimConfig())
    sim.write(volts(3.0))
    clock.advance(1.0)
    first = sim.read()
    before = sim.truth
    second = sim.read()
    assert sim.truth == before
    assert second.values[SLIP] == first.values[SLIP]


def _reading_sequence(seed: int) -> np.ndarray:
    sim, clock = make_sim(GripperSimConfig(), seed=seed)
    out = []
    for k in range(600):
        sim.write(volts(2.0 + 2.0 * math.sin(0.02 * k)))
        clock.advance(PERIOD_S)
        out.append(sim.read().values)
    return np.array(out)


def test_same_seed_gives_identical_readings() -> None:
    assert np.array_equal(_reading_sequence(7), _reading_sequence(7))


def test_different_seeds_give_different_readings() -> None:
    a, b = _reading_sequence(7), _reading_sequence(8)
    assert not np.array_equal(a[:, FORCE], b[:, FORCE])


def test_reset_with_seed_replays_the_run() -> None:
    sim, clock = make_sim(GripperSimConfig(), seed=3)
    sim.write(volts(3.0))
    first, t_first = run(sim, clock, 5.0)
    sim.reset(seed=3)
    sim.write(volts(3.0))
    second, t_second = run(sim, clock, 5.0)
    assert np.array_equal(np.array([r.values for r in first]), np.array([r.values for r in second]))
    for a, b in zip(t_first, t_second, strict=True):
        # The same physics; only the sub-step lengths differ in the last bits (clock time is larger).
        assert {k: v for k, v in b.items() if k != "t"} == pytest.approx(
            {k: v for k, v in a.items() if k != "t"}
        )


# ---------------------------------------------------------------------- faults


def _twin_runs(fault: Fault, seconds: float = 1.5) -> tuple[list[Reading], list[Reading]]:
    faulty, clock_f = make_sim(quiet_config(noise=GripperNoise()), seed=11)
    clean, clock_c = make_sim(quiet_config(noise=GripperNoise()), seed=11)
    faulty.inject(fault)
    faulty.write(volts(2.0))
    clean.write(volts(2.0))
    return run(faulty, clock_f, seconds)[0], run(clean, clock_c, seconds)[0]


def test_offset_fault_adds_magnitude_only_while_active() -> None:
    fault = Fault("offset", "force_mN", start_s=0.5, duration_s=0.5, magnitude=300.0)
    faulty, clean = _twin_runs(fault)
    n_active = 0
    for f, c in zip(faulty, clean, strict=True):
        active = 0.5 <= f.t < 1.0
        n_active += active
        assert f.values[FORCE] - c.values[FORCE] == pytest.approx(300.0 if active else 0.0, abs=1e-9)
        assert np.array_equal(np.delete(f.values, FORCE), np.delete(c.values, FORCE))
        assert f.faults == (frozenset({"offset"}) if active else frozenset())
    assert n_active == 29


def test_stuck_dropout_and_noise_burst_faults() -> None:
    stuck, clean = _twin_runs(Fault("stuck", "finger_gap_mm", start_s=0.2, duration_s=0.5))
    during = [(f, c) for f, c in zip(stuck, clean, strict=True) if 0.2 <= f.t < 0.7]
    assert len({f.values[GAP] for f, _ in during}) == 1
    assert len({c.values[GAP] for _, c in during}) > 5  # the fingers really moved
    dropout, clean = _twin_runs(Fault("dropout", "slip_mm_s", start_s=0.2, duration_s=0.3))
    for f, c in zip(dropout, clean, strict=True):
        if 0.2 <= f.t < 0.5:
            assert math.isnan(f.values[SLIP]) and "dropout" in f.faults
        else:
            assert np.array_equal(f.values, c.values)
    burst, clean = _twin_runs(Fault("noise_burst", "force_mN", magnitude=50.0), seconds=20.0)
    diff = np.array([f.values[FORCE] - c.values[FORCE] for f, c in zip(burst, clean, strict=True)])
    assert np.std(diff[200:]) == pytest.approx(50.0, rel=0.15)


def test_frame_loss_returns_stale_readings_with_growing_age() -> None:
    faulty, _ = _twin_runs(Fault("frame_loss", None, start_s=0.5, duration_s=0.2, magnitude=1.0))
    last_fresh = next(r for r in reversed(faulty) if r.t < 0.5)
    stale = [r for r in faulty if r.frame_age_s > 0]
    assert len(stale) == 12
    for k, r in enumerate(stale, start=1):
        assert r.t == last_fresh.t
        assert np.array_equal(r.values, last_fresh.values)
        assert r.frame_age_s == pytest.approx(k * PERIOD_S)
    assert all(r.frame_age_s == 0.0 for r in faulty if r.t >= 0.7)


def test_inject_unknown_sensor_raises() -> None:
    sim, _ = make_sim(GripperSimConfig())
    with pytest.raises(KeyError):
        sim.inject(Fault("offset", "torque_Nm", magnitude=1.0))
    with pytest.raises(ValueError):
        sim.inject(Fault("offset", None, magnitude=1.0))


# ---------------------------------------------------------------------- contract edges


def test_read_and_write_before_open_raise_backend_error() -> None:
    sim = GripperSim(GripperSimConfig(), clock=VirtualClock(), seed=0)
    with pytest.raises(BackendError):
        sim.read()
    with pytest.raises(BackendError):
        sim.write(volts(1.0))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_command_raises_and_keeps_previous_voltage(bad: float) -> None:
    sim, _ = make_sim(GripperSimConfig())
    sim.write(volts(3.0))
    with pytest.raises(BackendError):
        sim.write(volts(bad))
    assert sim.truth["motor_voltage_V"] == 3.0


def test_disabled_command_holds_zero_volts() -> None:
    sim, _ = make_sim(GripperSimConfig())
    sim.write(volts(3.0))
    sim.write(volts(4.0, enable=False))
    assert sim.truth["motor_voltage_V"] == 0.0


def test_safe_stops_the_drive_keeps_the_grip_and_is_idempotent() -> None:
    sim, clock = make_sim(quiet_config())
    grip(sim, clock, 3.0)
    sim.write(volts(5.0))
    clock.advance(PERIOD_S)
    sim.safe()
    assert sim.truth["motor_voltage_V"] == 0.0
    snapshot = sim.truth
    sim.safe()
    assert sim.truth == snapshot
    run(sim, clock, 2.0)
    assert sim.truth["finger_speed_mm_s"] == pytest.approx(0.0, abs=1e-9)
    assert sim.truth["dropped"] == 0.0
    assert sim.truth["grip_force_mN"] > 1400.0


def test_close_is_idempotent_and_makes_the_rig_safe() -> None:
    sim, clock = make_sim(GripperSimConfig())
    sim.write(volts(5.0))
    clock.advance(0.1)
    sim.close()
    assert sim.truth["motor_voltage_V"] == 0.0
    sim.close()
    with pytest.raises(BackendError):
        sim.read()


def test_context_manager_opens_and_closes() -> None:
    clock = VirtualClock()
    with GripperSim(GripperSimConfig(), clock=clock, seed=0) as sim:
        sim.write(volts(2.0))
        clock.advance(PERIOD_S)
        assert isinstance(sim.read(), Reading)
    assert sim.truth["motor_voltage_V"] == 0.0
    with pytest.raises(BackendError):
        sim.read()


def test_spec_names_sensors_and_actuator() -> None:
    sim, _ = make_sim(GripperSimConfig())
    assert (
        [s.name for s in sim.spec.sensors]
        == list(SENSOR_NAMES)
        == [
            "slip_mm_s",
            "force_mN",
            "finger_gap_mm",
            "contact",
            "crush_button",
            "dropped",
        ]
    )
    assert (sim.spec.sensors[SLIP].lo, sim.spec.sensors[SLIP].hi) == (0.0, 80.0)
    assert (sim.spec.sensors[FORCE].lo, sim.spec.sensors[FORCE].hi) == (0.0, 2500.0)
    (motor,) = sim.spec.actuators
    assert (motor.name, motor.lo, motor.hi, motor.safe) == ("motor_voltage_V", -1.5, 5.0, 0.0)
    assert sim.read().values.shape == (6,)


def test_created_through_the_registry() -> None:
    clock = VirtualClock()
    backend = create_backend("sim", GripperSimConfig(), clock=clock, seed=4)
    assert isinstance(backend, GripperSim)
    backend.open()
    clock.advance(PERIOD_S)
    assert backend.read().values.shape == (6,)
    backend.close()


# ---------------------------------------------------------------------- config


def test_config_from_a_toml_table() -> None:
    table = {
        "kind": "sim",
        "model": "gripper",
        "physics": {"contact_stiffness_mN_per_mm": 800, "crush_force_mN": 1800.0},
        "disturbance": {"script": "none", "mass_changes": [[1.0, 20.0]], "pulses": [[2.0, -0.5, 0.2]]},
        "force_offset_mN": 200.0,
        "force_offset_from_s": 5.5,
    }
    cfg = build(GripperSimConfig, table, file="gripper.toml", key="backend")
    assert cfg.physics.contact_stiffness_mN_per_mm == 800.0
    assert cfg.disturbance.mass_changes == ((1.0, 20.0),)
    assert cfg.disturbance.pulses == ((2.0, -0.5, 0.2),)
    assert cfg.force_offset_from_s == 5.5
    assert math.isinf(GripperSimConfig().force_offset_from_s)


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"disturbance": {"mass_changes": [[1.0, 50.0]]}}, "backend.disturbance.mass_changes[0]"),
        ({"disturbance": {"pulses": [[1.0, 0.5, 0.0]]}}, "backend.disturbance.pulses[0]"),
        ({"disturbance": {"script": "random"}}, "backend.disturbance.script"),
        ({"disturbance": {"minor_N": [0.7, 0.2]}}, "backend.disturbance.minor_N"),
        ({"initial": {"extra_mass_g": 41.0}}, "backend.initial.extra_mass_g"),
        ({"physics": {"mu_static": 0.0}}, "backend.physics.mu_static"),
        ({"physics": {"mu_kinetic": 0.6}}, "backend.physics.mu_kinetic"),
        ({"disturbance": {"seed": -1}}, "backend.disturbance.seed"),
    ],
)
def test_config_errors_name_the_key(table: dict, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        build(GripperSimConfig, table, file="gripper.toml", key="backend")
    assert key in str(err.value)


def test_config_module_imports_on_its_own() -> None:
    # hil.config imports this module at its end and this module imports hil.config: either order works.
    for module in ("hil.config.gripper", "hil.config"):
        done = subprocess.run([sys.executable, "-c", f"import {module}"], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
