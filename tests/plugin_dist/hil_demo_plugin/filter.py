"""Exponential smoothing of position and angle, with velocities from the smoothed differences."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from hil.config.tomlconf import field_range
from hil.core.backend import Reading
from hil.core.filters import Filter, State


@dataclass(frozen=True)
class SmoothingConfig:
    """``[filter]``: weight of the newest sample (1: no smoothing)."""

    kind: Literal["smoothing"] = "smoothing"
    weight: float = field(default=0.5, metadata=field_range(0.0, 1.0, lo_open=True))


class SmoothingFilter(Filter):
    def __init__(self, config: SmoothingConfig, period_s: float) -> None:
        self.config = config
        self.period_s = period_s
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None

    def update(self, reading: Reading, command_V: float) -> State:
        z = np.asarray(reading.values[:2], dtype=float)
        if self._x is None or not np.all(np.isfinite(self._x)):
            smoothed, rate = z.copy(), np.zeros(2)
        else:
            held = np.where(np.isfinite(z), z, self._x)  # a missing sample keeps the estimate
            smoothed = self._x + self.config.weight * (held - self._x)
            rate = (smoothed - self._x) / self.period_s
        self._x = smoothed
        x = np.array([smoothed[0], rate[0], smoothed[1], rate[1]])
        return State(reading.t, x, np.full(4, np.nan), reading, int(np.count_nonzero(~np.isfinite(z))))

    def state_dict(self) -> dict[str, Any]:
        return {"x": None if self._x is None else self._x.tolist()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        x = state.get("x")
        self._x = None if x is None else np.asarray(x, dtype=float)
        if self._x is not None and (self._x.shape != (2,) or not math.isfinite(float(self._x.sum()))):
            self._x = None
