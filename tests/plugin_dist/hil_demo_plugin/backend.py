"""A ball-on-beam linearised about the level beam: x'' = -(5/7) g th, th' = w, w' = (K u - w) / tau.

The same four sensors as hil's own beam (ball position, beam angle, the two end contacts), so that
the beam's filter, task and safety supervisor work on it unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from hil.common.errors import BackendError
from hil.config.tomlconf import field_range
from hil.core.backend import BackendSpec, ChannelSpec, Command, Fault, Reading, SimulatedBackend
from hil.core.clock import Clock


@dataclass(frozen=True)
class LinearBeamConfig:
    """``[backend]`` of the linearised beam (SI units)."""

    kind: Literal["linear-beam"] = "linear-beam"
    end_m: float = field(default=0.19, metadata=field_range(0.01, 1.0))
    tau_s: float = field(default=0.1, metadata=field_range(0.001, 10.0, lo_open=False))
    gain_rad_s_V: float = field(default=0.2, metadata=field_range(0.0, 10.0, lo_open=True))
    voltage_max_V: float = field(default=10.0, metadata=field_range(0.0, 100.0, lo_open=True))
    position_sigma_m: float = field(default=0.002, metadata=field_range(0.0, 0.1))
    start_spread_m: float = field(default=0.1, metadata=field_range(0.0, 1.0))
    step_s: float = field(default=0.005, metadata=field_range(0.0001, 0.1))


class LinearBeamSim(SimulatedBackend):
    """The linearised beam behind hil's backend contract, advanced to the clock on every read/write."""

    def __init__(self, config: LinearBeamConfig, *, clock: Clock, seed: int = 0) -> None:
        self.config = config
        self._clock = clock
        bumper = math.radians(20.0)
        self.spec = BackendSpec(
            sensors=(
                ChannelSpec("ball_position_m", "m", -config.end_m, config.end_m),
                ChannelSpec("beam_angle_rad", "rad", -bumper, bumper),
                ChannelSpec("left_contact", "1", 0.0, 1.0),
                ChannelSpec("right_contact", "1", 0.0, 1.0),
            ),
            actuators=(ChannelSpec("motor_voltage_V", "V", -config.voltage_max_V, config.voltage_max_V),),
        )
        self._bumper = bumper
        self._opened = False
        self.reset(seed)

    def open(self) -> None:
        self._opened = True
        self._t = self._clock.now()

    def close(self) -> None:
        self.safe()
        self._opened = False

    def safe(self) -> None:
        self._u = 0.0

    def read(self) -> Reading:
        if not self._opened:
            raise BackendError("linear beam: read() before open()")
        self._sync()
        end = self.config.end_m
        x = self._x + float(self._rng.normal(0.0, self.config.position_sigma_m))
        values = np.array([x, self._th, float(self._x <= -end), float(self._x >= end)])
        return Reading(self._t, values)

    def write(self, command: Command) -> None:
        self._sync()
        u = float(command.values[0]) if command.enable else 0.0
        if not math.isfinite(u):
            raise BackendError(f"linear beam: non-finite voltage {u!r}")
        umax = self.config.voltage_max_V
        self._u = min(max(u, -umax), umax)

    def advance(self, dt_s: float) -> None:
        c = self.config
        n = max(1, math.ceil(dt_s / c.step_s - 1e-9))
        h = dt_s / n
        for _ in range(n):  # semi-implicit Euler: stable for the small steps used here
            self._w += h * (c.gain_rad_s_V * self._u - self._w) / c.tau_s
            self._th = min(max(self._th + h * self._w, -self._bumper), self._bumper)
            self._v += h * (-5.0 / 7.0 * 9.81 * self._th)
            self._x += h * self._v
            if abs(self._x) >= c.end_m:
                self._x, self._v = math.copysign(c.end_m, self._x), 0.0
        self._t += dt_s

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        spread = self.config.start_spread_m
        self._x = float(self._rng.uniform(-spread, spread)) if spread > 0 else 0.0
        self._v = self._th = self._w = self._u = 0.0
        self._t = self._clock.now()

    def inject(self, fault: Fault) -> None:
        raise BackendError("linear beam: fault injection is not supported")

    @property
    def truth(self) -> dict[str, float]:
        return {
            "t": self._t,
            "ball_position_m": self._x,
            "ball_velocity_m_s": self._v,
            "beam_angle_rad": self._th,
        }

    def _sync(self) -> None:
        dt = self._clock.now() - self._t
        if dt > 0:
            self.advance(dt)
