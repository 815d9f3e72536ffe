"""The gripper's sensor model, shared by the analytic and the pybullet gripper (seed 001 section 2).

Slip from a roller encoder (the can's travel since the previous sample over the interval, with
noise while it moves, quantised, clipped), grip force from the finger's strain gauge (noise,
quantised, clipped to the sensor's range, plus the paper's force offset where the backend has one),
the finger gap (noise, quantised, clipped), the contact flag, the operator's crush button (pressed
while the force exceeds the crush force or the wall yielded since the previous sample) and the
dropped flag. Random numbers are drawn in blocks of ``BLOCK`` in a fixed order, so a seed gives the
same readings.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.core.backend import BackendSpec, ChannelSpec, Reading

BLOCK = 4096


def gripper_spec(physics: Any, noise: Any) -> BackendSpec:
    """The gripper's channels (both backends): slip mm/s, force mN, gap mm, three flags; voltage V."""
    return BackendSpec(
        sensors=(
            ChannelSpec("slip_mm_s", "mm/s", 0.0, noise.slip_max_mm_s),
            ChannelSpec("force_mN", "mN", 0.0, noise.force_max_mN),
            ChannelSpec("finger_gap_mm", "mm", 0.0, physics.gap_max_mm),
            ChannelSpec("contact", "1", 0.0, 1.0),
            ChannelSpec("crush_button", "1", 0.0, 1.0),
            ChannelSpec("dropped", "1", 0.0, 1.0),
        ),
        actuators=(ChannelSpec("motor_voltage_V", "V", physics.voltage_min_V, physics.voltage_max_V, 0.0),),
    )


class GripperSensorModel:
    """Mixin for a gripper backend; it provides ``_refill`` and ``_sample``.

    The backend supplies ``_rng``, ``config.noise``, ``_injector``, the state ``_t``, ``_sample_t``,
    ``_roller`` (mm since the last sample), ``_slip_reading``, ``_force`` (mN), ``_deform`` and
    ``_deform_sampled`` (mm), and the four methods below.
    """

    _rng: np.random.Generator
    config: Any
    _injector: Any
    _t: float
    _sample_t: float
    _roller: float
    _slip_reading: float
    _force: float
    _deform: float
    _deform_sampled: float

    def _true_gap_mm(self) -> float:
        """The finger gap now, mm."""
        raise NotImplementedError

    def _gap_limit_mm(self) -> float:
        """The widest gap the sensor reports, mm."""
        raise NotImplementedError

    def _crush_force_mN(self) -> float:
        """The force beyond which the can's wall yields (the crush button's threshold), mN."""
        raise NotImplementedError

    def _can_dropped(self) -> bool:
        """True once the can has fallen out of the grip."""
        raise NotImplementedError

    def _force_offset_mN(self) -> float:
        """A sensor offset added to the force reading now (the paper's failure), mN; none by default."""
        return 0.0

    def _refill(self) -> None:
        self._normals = self._rng.standard_normal((BLOCK, 3)).tolist()
        self._draw = 0

    def _sample(self) -> Reading:
        noise = self.config.noise
        if self._draw >= BLOCK:
            self._refill()
        n_slip, n_force, n_gap = self._normals[self._draw]
        self._draw += 1
        interval = self._t - self._sample_t
        if interval > 0.0:
            # The encoder counts the roller's travel since the previous sample.
            slip = abs(self._roller) / interval
            if self._roller != 0.0:
                slip = abs(slip + noise.slip_sigma_mm_s * n_slip)
            q = noise.slip_quantum_mm_s
            if q > 0:
                slip = round(slip / q) * q
            slip = min(slip, noise.slip_max_mm_s)
            self._slip_reading = slip
            self._roller = 0.0
            self._sample_t = self._t
        else:
            slip = self._slip_reading
        force = self._force + noise.force_sigma_mN * n_force + self._force_offset_mN()
        q = noise.force_quantum_mN
        if q > 0:
            force = round(force / q) * q
        force = min(max(force, 0.0), noise.force_max_mN)
        gap = self._true_gap_mm() + noise.gap_sigma_mm * n_gap
        q = noise.gap_quantum_mm
        if q > 0:
            gap = round(gap / q) * q
        gap = min(max(gap, 0.0), self._gap_limit_mm())
        crushing = self._force > self._crush_force_mN() or self._deform > self._deform_sampled
        self._deform_sampled = self._deform
        values = np.array(
            (
                slip,
                force,
                gap,
                1.0 if self._force > 0.0 else 0.0,
                1.0 if crushing else 0.0,
                1.0 if self._can_dropped() else 0.0,
            )
        )
        return self._injector.reading(self._t, values)
