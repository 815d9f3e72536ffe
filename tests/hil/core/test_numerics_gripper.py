"""The gripper's numerical paths: one implementation each, the same under both cores (hil.core.numerics).

Whole rigs: for seeds 0-9, the gripper rig built under ``numerics.selected("reference")`` and
under ``"fast"`` runs the same failures and longest run and ends with the same filter and learner
state bit for bit, with the raw filter and with the gripper's Kalman filter. Components:
the simulator's kernel, interpreted and compiled, reads and writes as the original interpreted
GripperSim did (tests/gripper_oracles.py), step by step, bit for bit, truth included, through
saturation, the end stops, drops and re-grips, mass ramps, pulses and the force offset; the
pybullet gripper's sample is the same model; the Kalman kernel, interpreted and compiled, gives
the same results bit for bit and follows filterpy to 1e-12 relative on sequences with outliers,
resyncs and missing readings. (GARIC's kernels: tests/learners/test_garic_kernels.py.)
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gripper_oracles import (
    FilterpyGripperKalman,
    LoopGripperSim,
    SensorState,
    experimenter_pulse_active,
    experimenter_pulse_mN,
    experimenter_take_mass,
    oracle_sample,
    raw_filter_oracle,
)

import learners.garic_kernels as garic_kernels
import sim_backends.gripper_kernels as gk
from hil.config import HilConfig, config_from_dict
from hil.config.filter import GripperKalmanConfig
from hil.config.gripper import (
    DisturbanceConfig,
    GripperInitial,
    GripperNoise,
    GripperPhysics,
    GripperSimConfig,
)
from hil.core import gripper_kalman_kernel as gkk
from hil.core import numerics
from hil.core.backend import Command, Reading
from hil.core.clock import VirtualClock
from hil.core.filters import GripperKalmanFilter, RawFilter
from hil.experiments.lockstep import run_lockstep
from learners import jit
from sim_backends.gripper import Experimenter, GripperSim

ROOT = Path(__file__).resolve().parents[3]
PERIOD_S = 0.017
RIG_TICKS = 2000


def _config(filter_kind: str | None = None, learner: str = "garic") -> HilConfig:
    table = tomllib.loads((ROOT / "deploy" / "gripper-sim.toml").read_text())
    if filter_kind is not None:
        table["filter"] = {"kind": filter_kind}
    if learner != "garic":  # the learner of deploy/gripper-srv.toml, on this rig
        srv = tomllib.loads((ROOT / "deploy" / "gripper-srv.toml").read_text())
        table["learner"] = srv["learner"]
        table["task"] = srv["task"]
    return config_from_dict(table, source="gripper-sim.toml")


def _run(config: HilConfig, core: str, seed: int, ticks: int) -> tuple[dict[str, Any], Any, Any]:
    with numerics.selected(core):
        session, summary = run_lockstep(config, seed=seed, max_ticks=ticks)
    return summary, session.rig.filter.state_dict(), session.rig.learner.state_dict()


def _same_state(ref: dict[str, Any], fast: dict[str, Any], atol: float) -> None:
    assert ref.keys() == fast.keys()
    for key, value in ref.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_allclose(fast[key], value, rtol=0.0, atol=atol, err_msg=key)
        elif isinstance(value, dict):
            _same_state(value, fast[key], atol)
        else:
            assert fast[key] == value, key


def _identical(ref: Any, fast: Any, where: str = "state") -> None:
    """Bit for bit (NaN where NaN): arrays, dicts, lists and scalars."""
    if isinstance(ref, dict):
        assert ref.keys() == fast.keys(), where
        for key in ref:
            _identical(ref[key], fast[key], f"{where}.{key}")
    elif isinstance(ref, np.ndarray) or isinstance(fast, np.ndarray):
        assert np.array_equal(np.asarray(ref), np.asarray(fast), equal_nan=True), where
    elif isinstance(ref, (list, tuple)):
        assert len(ref) == len(fast), where
        for i, (a, b) in enumerate(zip(ref, fast, strict=True)):
            _identical(a, b, f"{where}[{i}]")
    elif isinstance(ref, float) and math.isnan(ref):
        assert isinstance(fast, float) and math.isnan(fast), where
    else:
        assert ref == fast, where


# --- whole rigs ---------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(10))
def test_gripper_rig_fast_core_runs_as_the_reference(seed: int) -> None:
    config = _config()
    ref_summary, ref_filter, ref_learner = _run(config, "reference", seed, RIG_TICKS)
    fast_summary, fast_filter, fast_learner = _run(config, "fast", seed, RIG_TICKS)
    assert fast_summary["failures"] == ref_summary["failures"]
    assert fast_summary["longest_run_ticks"] == ref_summary["longest_run_ticks"]
    _identical(ref_filter, fast_filter, "filter")  # the raw filter: the readings themselves
    _identical(ref_learner, fast_learner, "learner")


@pytest.mark.parametrize("seed", range(10))
def test_gripper_rig_with_the_kalman_filter_runs_as_the_reference(seed: int) -> None:
    config = _config("gripper-kalman")
    ref_summary, ref_filter, ref_learner = _run(config, "reference", seed, RIG_TICKS)
    fast_summary, fast_filter, fast_learner = _run(config, "fast", seed, RIG_TICKS)
    assert fast_summary["failures"] == ref_summary["failures"]
    assert fast_summary["longest_run_ticks"] == ref_summary["longest_run_ticks"]
    _identical(ref_filter, fast_filter, "filter")
    _identical(ref_learner, fast_learner, "learner")


def test_the_cores_build_their_own_components() -> None:
    config = _config("gripper-kalman")
    for core in ("reference", "fast"):
        with numerics.selected(core):
            session, _ = run_lockstep(config, seed=0, max_ticks=1)
        rig = session.rig
        fast = core == "fast"
        assert rig.backend._kernel is jit.select(gk.gripper_step, fast)  # type: ignore[attr-defined]
        assert rig.filter._kernel is jit.select(gkk.gripper_kalman_step, fast)  # type: ignore[attr-defined]
        assert rig.learner._act is jit.select(garic_kernels.garic_act, fast)  # type: ignore[attr-defined]


def test_importing_the_gripper_does_not_import_numba() -> None:
    code = (
        "import sys, hil.core.filters, hil.core.rig, sim_backends.gripper, learners.garic\n"
        "assert 'numba' not in sys.modules, 'numba imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=60)


def test_the_gripper_kernels_are_marked_and_listed() -> None:
    for module in (gk, gkk):
        assert module.__name__ in numerics.KERNEL_MODULES
        assert list(jit.kernels_of(module))
        for fn in jit.kernels_of(module):
            jit.signature_of(fn)  # an explicit signature: compiled once, at build


# --- the simulator ------------------------------------------------------------------------------


def _sim_configs() -> list[GripperSimConfig]:
    base = GripperSimConfig(
        disturbance=DisturbanceConfig(script="paper", minor_every_s=(0.5, 1.5)),
        force_offset_mN=200.0,
        force_offset_from_s=2.0,
    )
    return [
        base,
        dataclasses.replace(base, physics=GripperPhysics(self_locking=False, friction="rubber")),
        dataclasses.replace(
            base,
            disturbance=DisturbanceConfig(
                script="none",
                mass_changes=((0.5, 20.0), (1.2, 5.0), (3.0, 40.0), (3.05, 0.0), (6.0, 30.0)),
                pulses=((0.3, 0.8, 0.2), (1.0, -0.5, 0.1), (4.0, 3.0, 0.5), (4.2, -2.0, 0.3)),
                mass_ramp_s=0.2,
                replace_after_s=0.3,
            ),
        ),
        # No can at first (the fingers close on nothing, to the end stop at 0), an infinite stall
        # force, a quiet gap sensor that reads 0 exactly, coarse quanta (ties of the rounding).
        dataclasses.replace(
            base,
            physics=GripperPhysics(stall_force_mN_per_V=math.inf, friction="rubber"),
            noise=GripperNoise(
                gap_sigma_mm=0.0, gap_quantum_mm=0.5, slip_quantum_mm_s=2.0, force_quantum_mN=10.0
            ),
            initial=GripperInitial(can_present=False),
            disturbance=DisturbanceConfig(script="paper", minor_every_s=(0.3, 0.8), replace_after_s=0.5),
        ),
    ]


def _same_reading(a: Reading, b: Reading) -> None:
    assert a.t == b.t
    np.testing.assert_array_equal(a.values, b.values)
    assert a.frame_age_s == b.frame_age_s or (
        a.frame_age_s != a.frame_age_s and b.frame_age_s != b.frame_age_s
    )
    assert a.faults == b.faults


def _voltage(rng: np.random.Generator, k: int) -> float:
    """Mostly within the amplifier's range, long opening and closing phases (the end stops, drops
    and re-grips), and now and then far beyond either limit (the amplifier saturates)."""
    phase = k % 300
    if phase < 60:
        return 5.0
    if phase < 110:
        return float(rng.choice((-1.5, -40.0)))
    if k % 17 == 0:
        return float(rng.choice((-1e3, 1e3, 5.0, -1.5)))
    return float(rng.uniform(-1.5, 5.0))


def _drive(sims: list[GripperSim], clocks: list[VirtualClock], ticks: int, seed: int) -> set[str]:
    """Read and write the sims in step, asserting identical readings and truth; what was visited."""
    rng = np.random.default_rng(seed)
    seen: set[str] = set()
    t = 0.0
    ref = sims[0]
    p = ref.config.physics
    for k in range(ticks):
        # Mostly the loop's period, sometimes a short or a long step (other sub-step counts).
        t += PERIOD_S if k % 7 else float(rng.choice((0.0004, 0.0031, 0.05)))
        u = _voltage(rng, k)
        for clock in clocks:
            clock.sleep_until(t)
        readings = [sim.read() for sim in sims]
        for r in readings[1:]:
            _same_reading(readings[0], r)
        if k % 11 == 0:  # a second read at the same time: the slip reading held, a new draw
            readings = [sim.read() for sim in sims]
            for r in readings[1:]:
                _same_reading(readings[0], r)
        if k % 13 == 0:  # a write later than the read: the write advances the simulator first
            t += 0.005
            for clock in clocks:
                clock.sleep_until(t)
        for sim in sims:
            sim.write(Command(np.array([u]), enable=k % 29 != 0))
        truths = [sim.truth for sim in sims]
        for truth in truths[1:]:
            assert truth == truths[0]
        truth = truths[0]
        values = readings[0].values
        seen.add(f"can {ref._can}")
        seen |= {"gap 0"} if truth["finger_gap_mm"] == 0.0 else set()
        seen |= {"gap max"} if truth["finger_gap_mm"] == p.gap_max_mm else set()
        seen |= {"u max"} if truth["motor_voltage_V"] == p.voltage_max_V else set()
        seen |= {"u min"} if truth["motor_voltage_V"] == p.voltage_min_V else set()
        seen |= {"ramp"} if ref._ramp[3] else set()
        seen |= {"pull"} if truth["disturbance_mN"] != 0.0 else set()
        seen |= {"slide"} if truth["slip_velocity_mm_s"] != 0.0 else set()
        seen |= {"crush"} if values[4] == 1.0 else set()
        seen |= {"slip read"} if values[0] > 0.0 else set()
        seen |= {"force max"} if values[1] == ref.config.noise.force_max_mN else set()
        if ref.config.force_offset_mN and truth["trial_time_s"] >= ref.config.force_offset_from_s:
            seen.add("offset")
        if k == ticks // 2:
            for sim in sims:
                sim.reset(3)
            truths = [sim.truth for sim in sims]
            for truth in truths[1:]:
                assert truth == truths[0]
    for sim in sims[1:]:
        assert sim.experimenter._pulse_i == ref.experimenter._pulse_i
        assert sim.experimenter._mass_i == ref.experimenter._mass_i
        assert np.array_equal(sim._st[: gk.S_DT], ref._st[: gk.S_DT])  # (then the kernel's inputs)
    return seen


@pytest.mark.parametrize("which", range(4))
def test_the_kernel_reads_and_writes_as_the_original_loop(which: int) -> None:
    """The oracle (the interpreted sub-step loop and sample as they were), the kernel interpreted
    (the reference core) and compiled (the fast core): the same readings and truth, bit for bit."""
    config = _sim_configs()[which]
    clocks = [VirtualClock(), VirtualClock(), VirtualClock()]
    with numerics.selected("reference"):
        oracle = LoopGripperSim(config, clock=clocks[0], seed=7)
        interpreted = GripperSim(config, clock=clocks[1], seed=7)
    with numerics.selected("fast"):
        compiled = GripperSim(config, clock=clocks[2], seed=7)
    assert interpreted._kernel is gk.gripper_step
    assert compiled._kernel is jit.compiled(gk.gripper_step)
    sims = [oracle, interpreted, compiled]
    for sim in sims:
        sim.open()
    seen = _drive(sims, clocks, 1500, which)
    # What the comparison above went through (the states it is only as good as).
    common = {"can 0", "can 1", "can 2", "u max", "u min", "gap max", "pull", "slide", "slip read"}
    common |= {"crush", "force max", "offset"}
    wanted = common | [set(), {"gap 0"}, {"ramp"}, {"gap 0"}][which]
    assert wanted <= seen, wanted - seen


def _hostile_state(rng: np.random.Generator, prm: np.ndarray) -> np.ndarray:
    """A state anywhere the physics can reach, and beyond (fast slides, huge forces, the ends)."""
    st = np.zeros(gk.S_SIZE)
    st[gk.S_GAP] = rng.choice((0.0, prm[gk.P_GAP_MAX], rng.uniform(-5.0, 100.0), rng.uniform(60.0, 70.0)))
    st[gk.S_V] = rng.choice((0.0, rng.normal(0.0, 50.0)))
    st[gk.S_DEFORM] = rng.choice((0.0, rng.uniform(0.0, 10.0)))
    st[gk.S_WIDTH] = prm[gk.P_DIAMETER] - st[gk.S_DEFORM]
    st[gk.S_FORCE] = rng.choice((0.0, rng.uniform(0.0, 5000.0)))
    st[gk.S_CAN] = rng.choice((gk.HELD, gk.GRIPPED, gk.AWAY))
    st[gk.S_Z] = rng.uniform(-45.0, 45.0)
    st[gk.S_W] = rng.choice((0.0, rng.normal(0.0, 1.0), rng.normal(0.0, 300.0)))
    st[gk.S_ROLLER] = rng.normal(0.0, 5.0)
    st[gk.S_EXTRA] = rng.uniform(0.0, 40.0)
    st[gk.S_AWAY_SINCE] = rng.uniform(0.0, 2.0)
    st[gk.S_RAMPING] = (
        rng.choice((0.0, 1.0)) if prm[gk.P_RAMP_S] > 0.0 else 0.0
    )  # (only a ramp that takes time)
    st[gk.S_RAMP_FROM], st[gk.S_RAMP_TO] = rng.uniform(0.0, 40.0, 2)
    st[gk.S_TE] = rng.uniform(0.0, 3.0)
    st[gk.S_RAMP_T0] = st[gk.S_TE] - rng.uniform(0.0, 0.3)
    st[gk.S_T] = st[gk.S_TE] + 10.0
    st[gk.S_U] = rng.choice((-1.5, 5.0, rng.uniform(-1.5, 5.0)))
    st[gk.S_SAMPLE_T] = st[gk.S_T] - rng.choice((0.0, 0.017, 1e-9))
    st[gk.S_SLIP_READING] = rng.uniform(0.0, 80.0)
    st[gk.S_DEFORM_SAMPLED] = st[gk.S_DEFORM] - rng.choice((0.0, 0.1))
    st[gk.S_DRAW] = rng.integers(0, 4096)
    st[gk.S_DT] = rng.choice((0.0, 1e-7, 0.017, 0.3))
    st[gk.S_SAMPLE] = rng.choice((0.0, 1.0))
    return st


@pytest.mark.parametrize("which", range(4))
def test_the_compiled_kernel_is_the_interpreted_one_on_hostile_states(which: int) -> None:
    config = _sim_configs()[which]
    prm = gk.pack_parameters(config)
    script = Experimenter(config.disturbance, 5)
    script.ensure(10.0)
    pulses, masses = script.pulse_table, script.mass_table
    normals = np.random.default_rng(1).standard_normal((4096, 3)) * 3.0
    step = jit.compiled(gk.gripper_step)
    rng = np.random.default_rng(which)
    for _ in range(1500):
        st = _hostile_state(rng, prm)
        st[gk.S_PULSE_I] = rng.integers(0, len(pulses) + 1)
        st[gk.S_MASS_I] = rng.integers(0, len(masses) + 1)
        a, b = st.copy(), st.copy()
        va, vb = np.full(6, -1.0), np.full(6, -1.0)
        gk.gripper_step(a, prm, pulses, masses, normals, va)
        step(b, prm, pulses, masses, normals, vb)
        assert np.array_equal(a, b, equal_nan=True), (st, a - b)
        assert np.array_equal(va, vb, equal_nan=True)


def test_the_kernel_refuses_other_types_at_once() -> None:
    step = jit.compiled(gk.gripper_step)
    st = np.zeros(gk.S_SIZE, dtype=np.float32)
    with pytest.raises(TypeError, match="compiled for"):
        step(st, np.zeros(gk.P_SIZE), np.zeros((0, 4)), np.zeros((0, 2)), np.zeros((4, 3)), np.zeros(6))


def test_the_quantiser_is_pythons_round() -> None:
    """(Interpreted here; compiled inside the kernel, which the test above compares.)"""
    rng = np.random.default_rng(4)
    xs = np.concatenate(
        (
            rng.uniform(-1e3, 1e3, 2000),
            np.arange(-20, 21) * 0.25,  # ties at q = 0.5
            np.arange(-20, 21) * 1.0,  # ties at q = 2
            [1e17, -1e17, 2.0**52 + 1.0, 4.5e15],
        )
    )
    for q in (0.5, 2.0, 0.3, 1e-3):
        for x in xs.tolist():
            assert gk.quantised(x, q) == round(x / q) * q, (x, q)


def test_the_experimenters_queries_are_the_lists_ones() -> None:
    """Experimenter.pulse_mN / pulse_active / take_mass (the kernel's helpers, on its arrays; the
    pybullet gripper and truth call them) against the list-based queries they replaced."""
    config = _sim_configs()[2].disturbance
    for disturbance in (config, _sim_configs()[0].disturbance):
        a, b = Experimenter(disturbance, 3), Experimenter(disturbance, 3)
        t = 0.0
        rng = np.random.default_rng(2)
        while t < 40.0:
            dt = float(rng.choice((0.001, 0.017, 0.2)))
            a.ensure(t + dt)
            b.ensure(t + dt)
            assert a.pulse_active(t, t + dt) == experimenter_pulse_active(b, t, t + dt)
            for s in (t, t + 0.5 * dt):
                assert a.pulse_mN(s) == experimenter_pulse_mN(b, s)
            assert a.take_mass(t) == experimenter_take_mass(b, t)
            assert (a._pulse_i, a._mass_i) == (b._pulse_i, b._mass_i)
            t += dt


@pytest.mark.parametrize("core", ["reference", "fast"])
def test_the_bullet_gripper_samples_with_the_kernel(core: str) -> None:
    """The pybullet gripper's readings are the analytic sensor model as it was, on its state."""
    pytest.importorskip("pybullet")
    from hil.config.bullet import BulletGripperConfig
    from sim_backends.bullet.gripper import BulletGripper

    config = BulletGripperConfig(disturbance=DisturbanceConfig(script="paper", minor_every_s=(0.5, 1.5)))
    clock = VirtualClock()
    with numerics.selected(core):
        rig = BulletGripper(config, clock=clock, seed=3)
    assert rig._kernel is jit.select(gk.gripper_step, core == "fast")
    rig.open()
    rng = np.random.default_rng(1)
    seen = set()
    try:
        for k in range(250):
            clock.advance(PERIOD_S)
            rig._sync()
            state = SensorState(
                rig._t,
                rig._sample_t,
                rig._roller,
                rig._slip_reading,
                rig._force,
                rig._deform,
                rig._deform_sampled,
                rig._gap_mm(),
                rig._dropped(),
            )
            normals = rig._normal_block[rig._draw].tolist()
            expected = oracle_sample(
                state, config.noise, config.physics.gap_max_mm, config.physics.crush_force_mN, normals
            )
            reading = rig._sample()
            assert reading.values.tolist() == expected
            assert (rig._roller, rig._slip_reading, rig._sample_t) == (
                state.roller,
                state.slip_reading,
                state.sample_t,
            )
            seen |= {i for i, v in enumerate(expected) if v > 0.0}
            rig.write(Command(np.array([float(rng.uniform(0.0, 5.0)) if k % 100 < 80 else -1.5])))
    finally:
        rig.close()
    assert {1, 2, 3} <= seen  # force, gap, contact (and slip where the can moved)


# --- the Kalman filter ----------------------------------------------------------------------------


def _kalman_readings(rng: np.random.Generator, n: int) -> list[Reading]:
    """Force and slip with outliers (gated), runs of them (resyncs), missing readings (NaN and
    inf), a first reading that is missing, readings beyond the force range and below zero."""
    out = []
    force = 800.0
    for k in range(n):
        force = max(0.0, force + rng.normal(0.0, 20.0))
        if k % 400 == 200:
            force = 0.0  # a drop: a real step
        slip = abs(rng.normal(0.0, 2.0))
        f_read = force + rng.normal(0.0, 5.0)
        if k % 37 == 5:
            f_read += 900.0  # an outlier (gated), twice in a row now and then (a resync)
        if k % 37 == 6 and k % 2:
            f_read += 900.0
        if k % 53 == 9:
            slip += 60.0
        if k % 59 == 7:
            slip -= 30.0  # below zero: the estimate is projected
        if k % 97 == 13 or k == 0:
            slip = math.nan  # a missing reading
        if k % 89 == 21:
            f_read = math.nan
        if k % 151 == 40:
            f_read = math.inf
        if k % 131 == 77:
            slip = f_read = math.nan
        if k % 211 == 100:
            f_read = 4000.0  # beyond the range: the estimate stays within it
        out.append(Reading(k * PERIOD_S, np.array([slip, f_read, 20.0, 1.0, 0.0, 0.0])))
    return out


def _close(a: np.ndarray | float, b: np.ndarray | float, what: str, scale: float = 0.0) -> None:
    """Within 1e-12 of the oracle relative to the quantity's scale: its largest entry, or ``scale``
    if larger (a rate near zero beside a force of 900 mN carries the force's rounding, and an
    innovation, a reading minus a prediction, the reading's)."""
    a, b = np.atleast_1d(np.asarray(a, dtype=float)), np.atleast_1d(np.asarray(b, dtype=float))
    assert np.array_equal(np.isfinite(a), np.isfinite(b)), what
    finite = np.isfinite(a)
    scale = max(scale, float(np.max(np.abs(b[finite]), initial=0.0)))
    assert np.all(np.abs(a[finite] - b[finite]) <= 1e-12 * scale), (what, a, b)


@pytest.mark.parametrize("max_rejects", [0, 1, 3])
def test_the_kalman_kernel_follows_filterpy_and_is_bit_exact_compiled(max_rejects: int) -> None:
    config = GripperKalmanConfig(gate_max_rejects=max_rejects)
    oracle = FilterpyGripperKalman(config, PERIOD_S)
    with numerics.selected("reference"):
        interpreted = GripperKalmanFilter(config, PERIOD_S)
    with numerics.selected("fast"):
        compiled = GripperKalmanFilter(config, PERIOD_S)
    assert interpreted._kernel is gkk.gripper_kalman_step
    assert compiled._kernel is jit.compiled(gkk.gripper_kalman_step)
    gates = set()
    for reading in _kalman_readings(np.random.default_rng(5 + max_rejects), 2000):
        o = oracle.update(reading)
        a = interpreted.update(reading, 0.0)
        b = compiled.update(reading, 0.0)
        _identical((a.x, a.variance, a.rejected, a.innovation), (b.x, b.variance, b.rejected, b.innovation))
        _identical(interpreted.state_dict(), compiled.state_dict())
        _close(a.x, o.x, "x")
        _close(a.variance, o.variance, "variance")
        assert a.rejected == o.rejected
        assert [i.status for i in a.innovation] == [i[2] for i in o.innovation]
        for ia, io, z in zip(
            a.innovation, o.innovation, reading.values[: len(a.innovation)].tolist(), strict=True
        ):
            _close(ia.value, io[0], "innovation", abs(z))
            _close(ia.variance, io[1], "innovation variance")
        state = interpreted.state_dict()
        _close(state["x"], oracle.kf.x, "state x")
        _close(state["P"], oracle.kf.P, "state P")
        assert state["consecutive_rejects"].tolist() == oracle.consecutive
        gates.update(i.status for i in a.innovation)
    assert interpreted.rejected_total == compiled.rejected_total == oracle.rejected_total > 0
    # use, reject (none when every rejection resyncs), resync, missing and outside all happened
    assert {0, 2, 3, 4} | ({1} if max_rejects else set()) <= gates


def test_the_kalman_kernels_first_tick_centres_on_the_reading() -> None:
    config = GripperKalmanConfig()
    for values, rejected in (
        ([3.0, 700.0], 0),
        ([math.nan, 700.0], 1),
        ([-2.0, math.inf], 1),
        ([1.0, 9e3], 0),
    ):
        reading = Reading(0.0, np.array([*values, 20.0, 1.0, 0.0, 0.0]))
        oracle = FilterpyGripperKalman(config, PERIOD_S).update(reading)
        for core in ("reference", "fast"):
            with numerics.selected(core):
                s = GripperKalmanFilter(config, PERIOD_S).update(reading, 0.0)
            assert s.innovation == ()
            assert s.rejected == oracle.rejected == rejected
            _identical((s.x, s.variance), (oracle.x, oracle.variance))


def test_an_old_checkpoint_loads_and_continues_as_filterpy() -> None:
    """The state_dict layout (x 3 x 1, P 3 x 3, consecutive rejections) is the filterpy filter's."""
    config = GripperKalmanConfig()
    rng = np.random.default_rng(3)
    m = rng.normal(size=(3, 3))
    state = {
        "kind": "gripper-kalman",
        "initialised": True,
        "x": np.array([[850.0], [-12.5], [3.0]]),
        "P": m @ m.T + np.diag([20.0, 1e4, 1.0]),
        "rejected_total": 7,
        "consecutive_rejects": np.array([1, 0], dtype=np.int64),
    }
    oracle = FilterpyGripperKalman(config, PERIOD_S)
    oracle.load(state["x"], state["P"], [1, 0])
    filters = []
    for core in ("reference", "fast"):
        with numerics.selected(core):
            f = GripperKalmanFilter(config, PERIOD_S)
        f.load_state_dict(state)
        _identical(f.state_dict(), state)
        filters.append(f)
    for reading in _kalman_readings(np.random.default_rng(9), 200)[1:]:
        o = oracle.update(reading)
        a, b = (f.update(reading, 0.0) for f in filters)
        _identical((a.x, a.variance), (b.x, b.variance))
        _close(a.x, o.x, "x")
    assert filters[0].rejected_total == filters[1].rejected_total == 7 + oracle.rejected_total


@pytest.mark.parametrize("which", ["both", "slip", "force"])
def test_a_singular_innovation_covariance_raises_and_keeps_the_state(which: str) -> None:
    prm = gkk.pack_parameters(
        dt=PERIOD_S, r_slip=0.0, r_force=0.0, force_accel_var=0.0, slip_step_var=0.0,
        gate2=25.0, max_rejects=1, force_max=2500.0, p_rate=0.0,
    )  # fmt: skip
    st = np.zeros(gkk.S_SIZE)
    st[gkk.S_INIT] = 1.0  # P = 0, no process noise, no measurement noise: S = 0
    st[gkk.S_X : gkk.S_X + 3] = (100.0, 0.0, 1.0)
    slip, force = {"both": (1.0, 100.0), "slip": (1.0, math.nan), "force": (math.nan, 100.0)}[which]
    for step in (gkk.gripper_kalman_step, jit.compiled(gkk.gripper_kalman_step)):
        s = st.copy()
        io = np.zeros(gkk.IO_SIZE)
        io[gkk.IO_SLIP], io[gkk.IO_FORCE] = slip, force
        step(s, prm, io)
        assert io[gkk.IO_SINGULAR] == 1.0
        assert np.array_equal(s, st)
    with numerics.selected("reference"):
        f = GripperKalmanFilter(GripperKalmanConfig(), PERIOD_S)
    f._prm = prm
    f._st[:] = st
    with pytest.raises(np.linalg.LinAlgError, match="singular"):
        f.update(Reading(0.0, np.array([slip, force, 0.0, 0.0, 0.0, 0.0])), 0.0)


def test_the_kalman_kernel_is_bit_exact_compiled_on_hostile_states() -> None:
    step = jit.compiled(gkk.gripper_kalman_step)
    rng = np.random.default_rng(11)
    for _ in range(3000):
        config = GripperKalmanConfig(
            gate_max_rejects=int(rng.integers(0, 3)), gate_sigma=float(rng.uniform(1.0, 6.0))
        )
        prm = GripperKalmanFilter(config, PERIOD_S)._prm
        st = np.zeros(gkk.S_SIZE)
        m = rng.normal(size=(3, 3)) * rng.choice((1e-3, 1.0, 1e3))
        st[gkk.S_X : gkk.S_X + 3] = rng.normal(0.0, 1e3, 3)
        st[gkk.S_P : gkk.S_P + 9] = (m @ m.T).ravel()
        st[gkk.S_C0], st[gkk.S_C1] = rng.integers(0, 4, 2)
        st[gkk.S_INIT] = rng.choice((0.0, 1.0))
        io = np.zeros(gkk.IO_SIZE)
        io[gkk.IO_SLIP] = rng.choice((math.nan, math.inf, -1.0, rng.normal(0.0, 1e3)))
        io[gkk.IO_FORCE] = rng.choice((math.nan, -math.inf, 3e3, rng.normal(0.0, 1e3)))
        a, b, ia, ib = st.copy(), st.copy(), io.copy(), io.copy()
        gkk.gripper_kalman_step(a, prm, ia)
        step(b, prm, ib)
        assert np.array_equal(a, b, equal_nan=True)
        assert np.array_equal(ia, ib, equal_nan=True)


# --- the raw filter ------------------------------------------------------------------------------


def test_raw_filter_passes_readings_as_the_numpy_formulation() -> None:
    filt = RawFilter(2)
    last = np.zeros(2)
    rejected_total = 0
    readings = _kalman_readings(np.random.default_rng(8), 500)
    readings.append(Reading(9.0, np.array([1, 2, 3, 4, 5, 6])))  # an integer reading
    for reading in readings:
        s = filt.update(reading, 0.0)
        x, rejected = raw_filter_oracle(reading.values[:2], last)
        last = x
        rejected_total += rejected
        np.testing.assert_array_equal(s.x, x)
        assert s.x.dtype == np.float64
        np.testing.assert_array_equal(s.variance, np.full(2, math.nan))
        assert (s.t, s.rejected, s.innovation) == (reading.t, rejected, ())
    assert filt.rejected_total == rejected_total > 0
    restored = RawFilter(2)
    restored.load_state_dict(filt.state_dict())
    _same_state(filt.state_dict(), restored.state_dict(), 0.0)
