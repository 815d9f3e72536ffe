"""``[safety]``: the supervisor's limits for the beam and the gripper (it has the last word)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from hil.config.tomlconf import field_range


@dataclass(frozen=True)
class SafetyConfig:
    """``[safety]``: the supervisor's limits (the last word before the wire)."""

    kind: Literal["beam"] = "beam"
    voltage_limit_V: float = field(default=10.0, metadata=field_range(0.0, 1000.0))
    """Commands are clamped to +-voltage_limit_V."""
    slew_V_per_s: float = field(default=400.0, metadata=field_range(0.0, 1e6, lo_open=True))
    """Largest change of the command per second (400 V/s = 20 V per 50 ms tick)."""
    bumper_deg: float = field(default=20.0, metadata=field_range(1.0, 60.0))
    """Where the rig's beam bumpers are, deg, as measured on the rig (the supervisor's own
    knowledge: it never reads a simulated rig's ``[backend.physics]``)."""
    bumper_margin_deg: float = field(default=0.5, metadata=field_range(0.0, 10.0))
    """Within this of a bumper, no command may push the beam further into it."""
    stale_after_s: float = field(default=0.15, metadata=field_range(0.0, 60.0, lo_open=True))
    """Sensor data older than this gives the safe command."""
    angle_plausible_deg: float = field(default=25.0, metadata=field_range(0.0, 180.0))
    """An angle reading beyond this (past the bumpers) is implausible: safe command."""
    position_plausible_m: float = field(default=0.25, metadata=field_range(0.0, 10.0))
    """A position reading beyond this (off the strip) is implausible: safe command."""
    implausible_trip_ticks: int = field(default=3, metadata=field_range(1, 10000))
    """Consecutive ticks of missing or implausible data before the supervisor trips (a single
    dropped sample is bridged by the filter)."""

    def validate(self) -> None:
        if not self.bumper_margin_deg < self.bumper_deg:
            raise ValueError(
                (
                    "bumper_margin_deg",
                    f"must be less than bumper_deg ({self.bumper_deg}), got {self.bumper_margin_deg}",
                )
            )


@dataclass(frozen=True)
class GripperSafetyConfig:
    """``[safety]`` with ``kind = "gripper"``: limits of the two-finger gripper."""

    kind: Literal["gripper"] = "gripper"
    voltage_min_V: float = field(default=-1.5, metadata=field_range(-100.0, 0.0))
    voltage_max_V: float = field(default=5.0, metadata=field_range(0.0, 100.0))
    slew_V_per_s: float = field(default=600.0, metadata=field_range(0.0, 1e6, lo_open=True))
    """Largest change per second (600 V/s = 10.2 V per 17 ms tick: the full range in one tick)."""
    force_limit_mN: float = field(default=2400.0, metadata=field_range(0.0, 1e5))
    """At or above this measured force, no command may close the fingers further."""
    stale_after_s: float = field(default=0.06, metadata=field_range(0.0, 60.0, lo_open=True))
    implausible_trip_ticks: int = field(default=3, metadata=field_range(1, 10000))
