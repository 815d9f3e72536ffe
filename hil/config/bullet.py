"""Configuration of the pybullet ball-on-beam rig (``[backend]`` with ``kind = "bullet"``).

The physical, sensor and initial-state tables are the analytic beam's (:class:`~hil.config.BeamPhysics`,
:class:`~hil.config.BeamNoise`, :class:`~hil.config.BeamInitial`), so the same numbers drive both
simulators and :mod:`hil.experiments.beam_crosscheck` can compare them. ``physics.substep_s`` is not
used here: pybullet steps at ``timestep_s``. :mod:`sim_backends.bullet.beam` documents the model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from hil.config.beam import BeamInitial, BeamNoise, BeamPhysics
from hil.config.fault import FaultConfig, refuse_gain_faults
from hil.config.gripper import DisturbanceConfig, GripperInitial, GripperNoise, GripperPhysics
from hil.config.tomlconf import field_range


@dataclass(frozen=True)
class BulletBeamConfig:
    """``[backend]`` of the ball-on-beam rig simulated in pybullet."""

    kind: Literal["bullet"] = "bullet"
    model: Literal["beam"] = "beam"
    physics: BeamPhysics = field(default_factory=BeamPhysics)
    noise: BeamNoise = field(default_factory=BeamNoise)
    initial: BeamInitial = field(default_factory=BeamInitial)
    faults: tuple[FaultConfig, ...] = ()
    gui: bool = False
    """Open the pybullet GUI (for a person at a screen; needs a display). False: headless DIRECT."""
    timestep_s: float = field(default=1.0 / 400.0, metadata=field_range(1e-4, 0.01))
    """pybullet step, s. The physics advances in whole steps, so a tick is simulated to within one
    step of the clock; 1/400 s divides the beam's 50 ms period exactly."""
    solver_iterations: int = field(default=20, metadata=field_range(1, 1000))
    """Constraint-solver iterations per step (pybullet's default is 50; a ball on a plate settles
    in far fewer, and each iteration costs loop time)."""
    ball_mass_kg: float = field(default=0.0669, metadata=field_range(1e-4, 10.0))
    """Mass of the 1 in (25.4 mm) steel ball: 7850 kg/m^3 x (4/3) pi (12.7 mm)^3."""
    ball_friction: float = field(default=0.6, metadata=field_range(0.0, 10.0))
    """Coulomb friction of ball on beam (steel on aluminium); high enough that the ball rolls
    without slipping up to the bumpers' 20 deg (needs mu > (2/7) tan 20 deg = 0.10)."""

    def validate(self) -> None:
        refuse_gain_faults(self.faults, "pybullet beam")


@dataclass(frozen=True)
class BulletGripperConfig:
    """``[backend]`` of the two-finger gripper simulated in pybullet (``model = "gripper"``).

    The physical, sensor, experimenter (``[backend.disturbance]``) and initial-state tables are the
    analytic gripper's, so the same numbers and the same scripted experimenter
    (:class:`sim_backends.gripper.Experimenter`) drive both simulators. Crushing is the analytic
    yield rule laid over the rigid pybullet can; ``substep_s``, ``mu_kinetic``, ``mu_per_mm_s`` and
    the force-offset failure are not used (:mod:`sim_backends.bullet.gripper` says why).
    """

    kind: Literal["bullet"] = "bullet"
    model: Literal["gripper"] = "gripper"
    physics: GripperPhysics = field(default_factory=GripperPhysics)
    noise: GripperNoise = field(default_factory=GripperNoise)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    initial: GripperInitial = field(default_factory=GripperInitial)
    faults: tuple[FaultConfig, ...] = ()
    gui: bool = False
    """Open the pybullet GUI (needs a display). False: headless DIRECT."""
    timestep_s: float = field(default=1.0 / 1000.0, metadata=field_range(1e-4, 0.01))
    """pybullet step, s (the physics advances in whole steps to the clock)."""

    def validate(self) -> None:
        refuse_gain_faults(self.faults, "pybullet gripper")
