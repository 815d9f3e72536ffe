"""Configuration of the simulated two-finger gripper (seed 001 section 2; docs/icd.md "The rigs").

``[backend]`` with ``kind = "sim"`` and ``model = "gripper"`` is a :class:`GripperSimConfig`; its tables
``[backend.physics]``, ``[backend.noise]``, ``[backend.disturbance]`` and ``[backend.initial]`` are the
classes below. :mod:`sim_backends.gripper` documents the model these numbers feed.

Why the numbers are what they are (the paper gives only the sensors, the voltage range, the can and
the 0-40 g of extra mass):

* The paper's teacher drove the gripper with keys for 0, 1.5, 2.7, 3.9 and 5 V and the learned rules
  keep a positive voltage while holding, so a voltage sets a grip force, not just a speed: the motor
  stalls against the can. ``stall_force_mN_per_V = 500`` makes full voltage stall at 2500 mN (the force
  sensor's full scale), 3.9 V at 1950 mN (just below the crush force) and 3 V at 1500 mN.
* The contact must be soft enough for a 17 ms loop to control: with 4 N/mm and the motor's 50 ms
  inertia the fingers slam into the can, and any closing voltage from 1.5 V up lands above the
  2000 mN crush force within a tick or two (the drive is self-locking, so an overshoot stays).
  0.5 N/mm for both contacts in series (rubber pads, the strain-gauged finger flexure, the thin can
  wall) gives a well-damped approach (4 % overshoot at a constant voltage) and a squeeze of 3 mm at
  1500 mN that the gap sensor can see.
* Slip of rubber pads on a can is rate-strengthening: without ``mu_per_mm_s`` any excess load would
  accelerate a 30 g can at metres per second squared, far past the slip sensor's 80 mm/s range in a
  tick, and no 17 ms controller could ever catch a slip (the paper's figures show caught slips).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from hil.config.fault import FaultConfig, refuse_gain_faults
from hil.config.tomlconf import field_range

MAX_EXTRA_MASS_G = 40.0
"""The paper's largest extra mass ("up to a maximum of approximately 40 g")."""


@dataclass(frozen=True)
class GripperPhysics:
    """Finger drive, can and contact of the two-finger gripper.

    Drive: v' = (v* - v) / tau with v* = K_v (u - F / stall_force_mN_per_V), v the closing speed of the
    fingers (mm/s, positive closes the gap), u the motor voltage and F the grip force. The gear is
    self-locking: the load can slow the drive to a stall but never back-drive it, so 0 V (or a
    voltage whose stall force is below the current grip) holds the gap and with it the grip force.
    """

    voltage_min_V: float = field(default=-1.5, metadata=field_range(-100.0, 0.0))
    """Most negative (opening) drive voltage; commands are clamped to it."""
    voltage_max_V: float = field(default=5.0, metadata=field_range(0.0, 100.0, lo_open=True))
    """Most positive (closing) drive voltage."""
    speed_per_V_mm_s: float = field(default=8.0, metadata=field_range(0.0, 1000.0, lo_open=True))
    """K_v: steady closing speed of the unloaded fingers per volt, mm/s per V (40 mm/s at 5 V: the
    open gripper closes onto the can in 0.6 s; it opens at 12 mm/s at -1.5 V)."""
    tau_s: float = field(default=0.05, metadata=field_range(1e-4, 10.0))
    """Mechanical time constant of the motor and gear train, s."""
    stall_force_mN_per_V: float = field(
        default=500.0, metadata=field_range(0.0, lo_open=True, allow_nonfinite=True)
    )
    """Grip force at which the drive stalls, per volt, mN/V. ``inf`` makes the drive an ideal speed
    source (the force then keeps growing while a positive voltage is applied)."""
    self_locking: bool = True
    """A self-locking gear (worm drive) holds the gap at 0 V. With ``false`` the drive is
    back-drivable: the can's elastic squeeze pushes the fingers open until the force falls to the
    stall force of the applied voltage, so holding a grip takes a steady voltage (the paper's
    "effective force is applied to the object using a moderate motor voltage")."""
    gap_max_mm: float = field(default=90.0, metadata=field_range(1.0, 1000.0))
    """Finger gap fully open, mm (end stop, inelastic). Fully closed is a gap of 0."""
    can_diameter_mm: float = field(default=66.0, metadata=field_range(1.0, 1000.0))
    """Diameter of the undeformed can (a 330 ml drinks can), mm."""
    contact_stiffness_mN_per_mm: float = field(default=500.0, metadata=field_range(1.0, 1e6))
    """k: grip force per mm of squeeze (can width minus gap) for both contacts together, mN/mm."""
    crush_force_mN: float = field(default=2000.0, metadata=field_range(0.0, 1e6, lo_open=True))
    """Grip force at which the can wall yields (crumples permanently), mN."""
    crush_hardening_mN_per_mm: float = field(default=200.0, metadata=field_range(0.0, 1e6))
    """The yield force grows by this much per mm of permanent deformation (the crumpled wall stiffens):
    a stalled drive at full voltage (2500 mN) crushes the can by 2.5 mm and stops."""
    friction: Literal["rate-strengthening", "rubber"] = "rate-strengthening"
    """The pads' sliding friction. ``rate-strengthening``: mu = mu_kinetic + mu_per_mm_s |w| from the
    first mm/s of slip, so every slip is catchable. ``rubber``: a viscoelastic curve with a static
    value, a narrow creep band up to a peak and weakening past it (``mu_creep_peak``,
    ``creep_speed_mm_s``, ``weakening_speed_mm_s``, ``mu_kinetic`` as its high-speed value): a load
    above the peak runs away (``deploy/gripper-sim-rubber.toml`` and docs/gripper-world.md)."""
    mu_static: float = field(default=0.5, metadata=field_range(0.0, 5.0, lo_open=True))
    """Static friction coefficient at each of the two contacts: the grip holds a load up to
    2 mu_static F (rubber pads on a painted can: 0.5 is a handbook-level value)."""
    mu_creep_peak: float = field(default=0.55, metadata=field_range(0.0, 5.0, lo_open=True))
    """Peak of the rubber's friction curve, reached at ``creep_speed_mm_s``: between 0 and that
    speed the can creeps (mu rises from mu_static, linearly), so a load up to 2 mu_creep_peak F
    only creeps and stops when the load falls or the grip rises. Viscoelastic rubber friction peaks
    about 10 % above its static value (Grosch-type master curves)."""
    creep_speed_mm_s: float = field(default=5.0, metadata=field_range(0.01, 1000.0))
    """Slip speed of the friction peak, mm/s: ten counts of the slip sensor, so incipient slip (a
    creep) is what the sensor sees first; rubber on smooth surfaces at room temperature peaks at
    millimetres to centimetres per second."""
    mu_kinetic: float = field(default=0.45, metadata=field_range(0.0, 5.0))
    """Kinetic friction coefficient. ``rate-strengthening``: at zero slip speed. ``rubber``: well past
    the peak (mu falls from mu_creep_peak towards this with the scale ``weakening_speed_mm_s``)."""
    weakening_speed_mm_s: float = field(default=40.0, metadata=field_range(0.01, 1000.0))
    """Speed scale of the weakening past the peak, mm/s: mu = mu_kinetic + (peak - mu_kinetic)
    exp(-(|w| - creep_speed) / weakening_speed). A load above 2 mu_creep_peak F runs away: the
    faster it slides, the less friction holds it."""
    mu_per_mm_s: float = field(default=0.004, metadata=field_range(0.0, 1.0))
    """Rate strengthening, per mm/s: ``rate-strengthening``: mu = mu_kinetic + this |w|; ``rubber``:
    added to the curve (0 there: none). The pybullet gripper uses it as its only speed dependence."""
    can_mass_g: float = field(default=30.0, metadata=field_range(1.0, 10000.0))
    """Mass of the empty can, g."""
    g_m_s2: float = field(default=9.81, metadata=field_range(0.0, 100.0))
    """Gravity, m/s^2 (a mass of m g weighs m * g_m_s2 mN)."""
    contact_length_mm: float = field(default=40.0, metadata=field_range(0.1, 1000.0))
    """Length of the finger pads along the can, mm: a can that slides this far (either way) from
    where it was put between the fingers leaves the pads and is dropped. Slips add up: nobody
    re-centres a can on the pads except by putting a dropped one back."""
    roller_reach_mm: float = field(default=2.0, metadata=field_range(0.0, 100.0))
    """The slip sensor's spring-mounted roller protrudes this far: it follows the can while the gap
    is at most the can width plus this, mm."""

    def validate(self) -> None:
        if self.mu_kinetic > self.mu_static:
            raise ValueError(("mu_kinetic", f"must not exceed mu_static ({self.mu_static!r})"))
        if self.mu_creep_peak < self.mu_static:
            raise ValueError(("mu_creep_peak", f"must not be below mu_static ({self.mu_static!r})"))


@dataclass(frozen=True)
class GripperNoise:
    """Sensor models (seed 001 section 2): range, resolution and noise of each sensor."""

    slip_max_mm_s: float = field(default=80.0, metadata=field_range(0.0, 1e4, lo_open=True))
    """Slip sensor range 0 .. slip_max, mm/s (the roller encoder saturates)."""
    slip_quantum_mm_s: float = field(default=0.5, metadata=field_range(0.0, 100.0))
    """Slip sensor resolution, mm/s (the encoder counts per sample)."""
    slip_sigma_mm_s: float = field(default=0.3, metadata=field_range(0.0, 100.0))
    """Count jitter while the roller turns, mm/s; a still roller reads exactly 0."""
    force_max_mN: float = field(default=2500.0, metadata=field_range(0.0, 1e6, lo_open=True))
    """Force sensor range 0 .. force_max, mN (the strain-gauge amplifier clips)."""
    force_quantum_mN: float = field(default=2.0, metadata=field_range(0.0, 1000.0))
    """Force sensor resolution, mN."""
    force_sigma_mN: float = field(default=5.0, metadata=field_range(0.0, 1000.0))
    """Gaussian noise of the strain-gauge bridge, mN (before quantisation and clipping)."""
    gap_sigma_mm: float = field(default=0.02, metadata=field_range(0.0, 10.0))
    """Noise of the finger-gap encoder, mm."""
    gap_quantum_mm: float = field(default=0.01, metadata=field_range(0.0, 10.0))
    """Resolution of the finger gap (the wire format's 0.01 mm), mm."""


def _check_interval(name: str, interval: tuple[float, float]) -> None:
    lo, hi = interval
    if not lo <= hi:
        raise ValueError((name, f"must be (lo, hi) with lo <= hi, got {interval!r}"))


@dataclass(frozen=True)
class DisturbanceConfig:
    """The experimenter: extra mass put into the can, manual displacements, putting a dropped can back.

    Times are trial time: seconds since the simulator was reset (created), not backend clock time.
    ``script = "paper"`` draws a pattern like seed 001 Figs. 9-11 from ``seed``: a major downward pull
    at ``major_at_s`` and every ``major_every_s`` after, smaller pulls and pushes every 1-2 s, and the
    extra mass changed every 5-7 s. The explicit ``mass_changes`` and ``pulses`` are played on top (and
    are all there is with ``script = "none"``). A pulse is a half-sine force on the can,
    ``amplitude * sin(pi (t - start) / duration)``, positive pulling down (with gravity), negative up.
    While the experimenter holds the can (before the grip carries it) and while it is away, pulses do
    nothing.
    """

    script: Literal["paper", "none"] = "paper"
    seed: int | None = field(default=None, metadata=field_range(0))
    """Seed of the "paper" pattern; None follows the backend's seed. Pin it to replay the same
    experimenter under different sensor noise (what the paper's experimenter tried to do by hand)."""
    mass_changes: tuple[tuple[float, float], ...] = ()
    """(time_s, extra_mass_g): from time_s the can carries extra_mass_g (0 .. 40 g)."""
    pulses: tuple[tuple[float, float, float], ...] = ()
    """(start_s, amplitude_N, duration_s): a manual displacement (amplitude positive down)."""
    major_at_s: float = field(default=3.0, metadata=field_range(0.0, allow_nonfinite=True))
    """First major pull of the "paper" script (the paper aligns its plots on it at 3 s), s."""
    major_every_s: float = field(default=10.0, metadata=field_range(1.0, allow_nonfinite=True))
    """Period of the major pulls, s (``inf``: only one)."""
    major_N: float = field(default=1.4, metadata=field_range(0.0, 100.0))
    """Amplitude of a major pull (drawn within +-10 %), N: with 1500 mN of grip the can slips a few
    mm; with much less it is pulled out."""
    major_duration_s: float = field(default=0.25, metadata=field_range(0.001, 10.0))
    minor_every_s: tuple[float, float] = field(default=(1.0, 2.0), metadata=field_range(0.05, 1e6))
    """Interval between minor displacements, uniform in (lo, hi), s."""
    minor_N: tuple[float, float] = field(default=(0.2, 0.7), metadata=field_range(0.0, 100.0))
    """Amplitude of a minor displacement, uniform in (lo, hi), N."""
    minor_duration_s: tuple[float, float] = field(default=(0.1, 0.3), metadata=field_range(0.001, 10.0))
    minor_up_fraction: float = field(default=0.3, metadata=field_range(0.0, 1.0))
    """Fraction of minor displacements that push the can up instead of pulling it down."""
    mass_every_s: tuple[float, float] = field(default=(5.0, 7.0), metadata=field_range(0.1, 1e6))
    """Interval between changes of the extra mass, uniform in (lo, hi), s."""
    mass_step_g: float = field(default=5.0, metadata=field_range(0.0, MAX_EXTRA_MASS_G))
    """The weights come in pieces of this mass: a drawn extra mass is a multiple of it (0: any), g."""
    replace_after_s: float = field(default=0.5, metadata=field_range(0.0, allow_nonfinite=True))
    """After a drop the experimenter puts the can back between the fingers this much later, s
    (``inf``: never). The can only fits once the gap is at least its width plus
    ``replace_clearance_mm``; until then the experimenter waits for the fingers to open."""
    replace_clearance_mm: float = field(default=2.0, metadata=field_range(0.0, 1000.0))
    mass_ramp_s: float = field(default=0.0, metadata=field_range(0.0, 10.0))
    """A mass change is a hand lowering a weight into the can (or lifting one out): the extra mass
    moves linearly to its new value over this time, s (0: a step)."""

    def validate(self) -> None:
        for i, (t, mass) in enumerate(self.mass_changes):
            if not (t >= 0.0 and math.isfinite(t)):
                raise ValueError((f"mass_changes[{i}]", f"time must be finite and >= 0, got {t!r}"))
            if not 0.0 <= mass <= MAX_EXTRA_MASS_G:
                raise ValueError((f"mass_changes[{i}]", f"extra mass must be in [0, 40] g, got {mass!r}"))
        for i, (t, amplitude, duration) in enumerate(self.pulses):
            if not (t >= 0.0 and math.isfinite(t)):
                raise ValueError((f"pulses[{i}]", f"start must be finite and >= 0, got {t!r}"))
            if not abs(amplitude) <= 100.0:
                raise ValueError((f"pulses[{i}]", f"amplitude must be in [-100, 100] N, got {amplitude!r}"))
            if not 0.0 < duration <= 60.0:
                raise ValueError((f"pulses[{i}]", f"duration must be in (0, 60] s, got {duration!r}"))
        for name in ("minor_every_s", "minor_N", "minor_duration_s", "mass_every_s"):
            _check_interval(name, getattr(self, name))


@dataclass(frozen=True)
class GripperInitial:
    """How a trial starts (seed 001: "each trial started with the gripper completely opened")."""

    gap_mm: float = field(default=90.0, metadata=field_range(0.0, 1000.0))
    """Finger gap at the start, mm (clamped to gap_max_mm)."""
    can_present: bool = True
    """The experimenter holds the can between the open fingers (and lets go once the grip carries
    its weight). False: the can is away and is put in after ``replace_after_s``."""
    extra_mass_g: float = field(default=0.0, metadata=field_range(0.0, MAX_EXTRA_MASS_G))
    """Extra mass in the can at the start, g."""


@dataclass(frozen=True)
class GripperSimConfig:
    """``[backend]`` of the analytic two-finger gripper (``kind = "sim"``, ``model = "gripper"``)."""

    kind: Literal["sim"] = "sim"
    model: Literal["gripper"] = "gripper"
    physics: GripperPhysics = field(default_factory=GripperPhysics)
    noise: GripperNoise = field(default_factory=GripperNoise)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    initial: GripperInitial = field(default_factory=GripperInitial)
    faults: tuple[FaultConfig, ...] = ()
    substep_s: float = field(default=0.001, metadata=field_range(1e-5, 0.017))
    """Longest integration sub-step, s. The stiffest dynamics are the contact (about 13 rad/s with the
    defaults) and a slipping can under the pads' rate-strengthening friction (time constant down to
    ~6 ms, integrated implicitly); 1 ms resolves contact and drop events to 1 ms, costs ~17 steps
    per 17 ms tick, and changes results by < 1 % against 0.1 ms."""
    force_offset_mN: float = field(default=0.0, metadata=field_range(-2500.0, 2500.0))
    """The paper's force-sensor failure (section 8.2): this offset is added to the force reading ..."""
    force_offset_from_s: float = field(default=math.inf, metadata=field_range(0.0, allow_nonfinite=True))
    """... from this trial time on, s (200 mN from 5.5 s reproduces section 8.2)."""

    def validate(self) -> None:
        refuse_gain_faults(self.faults, "gripper simulator")


__all__ = [
    "MAX_EXTRA_MASS_G",
    "DisturbanceConfig",
    "FaultConfig",
    "GripperInitial",
    "GripperNoise",
    "GripperPhysics",
    "GripperSimConfig",
]
