"""``[backend]`` of the analytic ball-on-beam simulator: physics, sensor noise, initial state."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from hil.config.fault import FaultConfig
from hil.config.tomlconf import field_range

# -- the beam rig (docs/icd.md "The rigs", seed 000 Fig. 9) ------------------------------------------


@dataclass(frozen=True)
class BeamPhysics:
    """Physical parameters of the ball-on-beam rig."""

    end_m: float = field(default=0.19, metadata=field_range(0.01, 1.0))
    """Ball end bumpers at +-end_m; the ball touching one is a failure (eq. 19)."""
    strip_half_length_m: float = field(default=0.2032, metadata=field_range(0.01, 1.0))
    """Half length of the pressure strip (the 16 in beam): the position sensor's range."""
    bumper_deg: float = field(default=20.0, metadata=field_range(1.0, 60.0))
    """Beam bumpers at +-bumper_deg (inelastic)."""
    tau_s: float = field(default=0.1, metadata=field_range(0.001, 10.0))
    """Motor time constant of th'' = (K u - th') / tau."""
    rate_at_full_rad_s: float = field(default=2.0, metadata=field_range(0.01, 100.0))
    """Steady-state beam rate at full voltage; K = rate_at_full / voltage_max."""
    voltage_max_V: float = field(default=10.0, metadata=field_range(0.1, 100.0))
    """Amplifier saturation (full command)."""
    g_m_s2: float = field(default=9.81, metadata=field_range(0.0, 100.0))
    ball_damping_per_s: float = field(default=0.05, metadata=field_range(0.0, 100.0))
    """Rolling resistance c of x'' = ... - c x' (a steel ball on aluminium rolls with little loss)."""
    roughness_m_s_sqrt_s: float = field(default=0.01, metadata=field_range(0.0, 10.0))
    """Beam-surface irregularities as a velocity random walk: left alone, the ball's velocity
    diffuses by this many m/s after 1 s (a real ball never sits perfectly still on a real beam)."""
    substep_s: float = field(default=0.005, metadata=field_range(1e-5, 0.05))
    """Longest integration sub-step."""


@dataclass(frozen=True)
class BeamNoise:
    """Sensor models of the beam (docs/icd.md "The rigs"): noise, outliers, quantisation."""

    position_sigma_m: float = field(default=0.002, metadata=field_range(0.0, 0.1))
    outlier_probability: float = field(default=0.01, metadata=field_range(0.0, 1.0))
    outlier_max_m: float = field(default=0.030, metadata=field_range(0.0, 0.5))
    """Outliers are uniform in +-outlier_max_m around the true position (the ball jumps)."""
    position_quantum_m: float = field(default=1e-4, metadata=field_range(0.0, 0.01))
    """ADC step of the pressure strip (12 bits over the 0.41 m strip)."""
    angle_sigma_rad: float = field(default=math.radians(0.2), metadata=field_range(0.0, 0.1))
    angle_quantum_rad: float = field(default=1e-4, metadata=field_range(0.0, 0.01))


@dataclass(frozen=True)
class BeamInitial:
    """Where the simulated ball and beam start (a real rig starts where it is)."""

    position_m: float = field(default=0.0, metadata=field_range(-1.0, 1.0))
    position_spread_m: float = field(default=0.1, metadata=field_range(0.0, 1.0))
    """The start position is drawn uniformly from position_m +- position_spread_m."""
    velocity_m_s: float = field(default=0.0, metadata=field_range(-10.0, 10.0))
    angle_deg: float = field(default=0.0, metadata=field_range(-60.0, 60.0))


@dataclass(frozen=True)
class SimBackendConfig:
    """``[backend]`` of an analytic simulated rig."""

    kind: Literal["sim"] = "sim"
    model: Literal["beam"] = "beam"
    physics: BeamPhysics = field(default_factory=BeamPhysics)
    noise: BeamNoise = field(default_factory=BeamNoise)
    initial: BeamInitial = field(default_factory=BeamInitial)
    faults: tuple[FaultConfig, ...] = ()


# The beam simulator is configured by this class; the alias reads better at the call site.
BeamSimConfig = SimBackendConfig
