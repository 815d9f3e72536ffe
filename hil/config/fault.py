"""``[[backend.faults]]``: a fault scheduled into a simulated backend (any rig kind)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hil.config.tomlconf import choices, field_range


@dataclass(frozen=True)
class FaultConfig:
    """A fault scheduled into a simulated backend (see :class:`hil.core.backend.Fault`)."""

    kind: str = field(metadata=choices("offset", "stuck", "dropout", "noise_burst", "frame_loss", "gain"))
    sensor: str | None = None
    start_s: float = field(default=0.0, metadata=field_range(0.0))
    duration_s: float = field(default=math.inf, metadata=field_range(0.0, allow_nonfinite=True))
    magnitude: float = 0.0

    def validate(self) -> None:
        if self.kind == "gain":
            if self.sensor is not None:
                raise ValueError(("sensor", "a gain fault changes the motor, not a sensor: leave sensor out"))
            if not self.magnitude > 0.0:
                raise ValueError(
                    (
                        "magnitude",
                        f"a gain fault multiplies the motor gain by it: must be > 0, got {self.magnitude}",
                    )
                )


def refuse_gain_faults(faults: tuple[FaultConfig, ...], simulator: str) -> None:
    """A ``validate`` check for simulators without the analytic beam's motor model.

    Raises:
        ValueError: ``("faults", ...)`` if one of ``faults`` is a gain fault.
    """
    if any(f.kind == "gain" for f in faults):
        raise ValueError(
            ("faults", f"a gain fault changes the analytic beam's motor; the {simulator} has none")
        )
