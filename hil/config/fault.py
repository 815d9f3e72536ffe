"""``[[backend.faults]]``: a fault scheduled into a simulated backend (any rig kind)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hil.config.tomlconf import choices, field_range


@dataclass(frozen=True)
class FaultConfig:
    """A fault scheduled into a simulated backend (see :class:`hil.core.backend.Fault`)."""

    kind: str = field(metadata=choices("offset", "stuck", "dropout", "noise_burst", "frame_loss"))
    sensor: str | None = None
    start_s: float = field(default=0.0, metadata=field_range(0.0))
    duration_s: float = field(default=math.inf, metadata=field_range(0.0, allow_nonfinite=True))
    magnitude: float = 0.0
