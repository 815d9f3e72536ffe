"""The beam's sensor model, shared by the analytic and the pybullet beam (docs/icd.md "The rigs").

Pressure-strip ball position with Gaussian noise and a fraction of outliers (the ball jumps),
quantised to the ADC step and clipped to the strip; potentiometer angle with noise, quantised; the
two end-contact switches: :func:`sim_backends.beam_kernel.beam_sample`, the one implementation.
Random numbers are drawn in blocks of ``BLOCK`` (one numpy call per few thousand ticks instead of
three per tick), in a fixed order, so a seed gives the same readings.
"""

from __future__ import annotations

from typing import Any

import numpy as np

import sim_backends.beam_kernel as beam_kernel
from hil.core import numerics
from hil.core.backend import BackendSpec, ChannelSpec, Reading
from learners import jit

BLOCK = 4096
POSITION = 0  # index of the ball position in the spec's sensors


def beam_spec(physics: Any, bumper_rad: float) -> BackendSpec:
    """The beam's channels (both backends): ball position m, beam angle rad, two end switches; voltage V."""
    return BackendSpec(
        sensors=(
            ChannelSpec("ball_position_m", "m", -physics.strip_half_length_m, physics.strip_half_length_m),
            ChannelSpec("beam_angle_rad", "rad", -bumper_rad - 0.05, bumper_rad + 0.05),
            ChannelSpec("left_contact", "1", 0.0, 1.0),
            ChannelSpec("right_contact", "1", 0.0, 1.0),
        ),
        actuators=(ChannelSpec("motor_voltage_V", "V", -physics.voltage_max_V, physics.voltage_max_V, 0.0),),
    )


class BeamSensorModel:
    """Mixin for a beam backend; it provides ``_sensor_setup``, ``_refill``, ``_roughness`` and
    ``_sample`` (the model itself is :func:`sim_backends.beam_kernel.beam_sample`).

    The backend supplies ``_rng``, ``config.noise``, ``spec``, ``_end`` (m), ``_injector``, ``_t`` (s)
    and :meth:`_true_position_angle`, and calls :meth:`_sensor_setup` once when built.
    """

    end_contact_tol_m = 0.0
    """An end switch closes this close to the end stop, m (a simulated contact may not touch exactly)."""

    _rng: np.random.Generator
    config: Any
    spec: Any
    _end: float
    _injector: Any
    _t: float
    _kp: np.ndarray  # the kernels' parameters (beam_kernel.P_*): the sensors', and the analytic physics
    _sample_kernel: Any
    # Blocks of draws (_refill)
    _noise_array: np.ndarray  # rows [position normal, angle normal, outlier uniform, outlier size uniform]
    _draw: int
    _walk: list[float]
    _walk_array: np.ndarray  # the same draws as _walk, for a kernel
    _walk_i: int

    def _sensor_setup(self) -> None:
        """The kernels' parameter array with the sensors' part filled, and the sample kernel of the
        core selected now (:func:`hil.core.numerics.fast`)."""
        self._kp = np.zeros(beam_kernel.N_PARAMS)
        beam_kernel.pack_sensor_parameters(
            self._kp, self.config.noise, self.spec.sensors[POSITION].hi, self._end, self.end_contact_tol_m
        )
        self._sample_kernel = jit.select(beam_kernel.beam_sample, numerics.fast())
        self._sample_values = np.empty(4)

    def _true_position_angle(self) -> tuple[float, float]:
        """The true ball position (m) and beam angle (rad) now."""
        raise NotImplementedError

    def _roughness(self, n: int) -> list[float]:
        """``n`` standard normal draws for the surface-roughness random walk, from the block."""
        if self._walk_i + n > len(self._walk):
            self._new_walk(n)
        i = self._walk_i
        self._walk_i = i + n
        return self._walk[i : i + n]

    def _roughness_block(self, n: int) -> tuple[np.ndarray, int]:
        """The same draws as :meth:`_roughness`, as (block, first index) for a kernel."""
        if self._walk_i + n > len(self._walk):
            self._new_walk(n)
        i = self._walk_i
        self._walk_i = i + n
        return self._walk_array, i

    def _new_walk(self, n: int) -> None:
        self._walk_array = self._rng.standard_normal(max(BLOCK, n))
        self._walk = self._walk_array.tolist()
        self._walk_i = 0

    def _refill(self) -> None:
        normals = self._rng.standard_normal((BLOCK, 2))
        uniforms = self._rng.random((BLOCK, 2))
        self._noise_array = np.ascontiguousarray(np.hstack((normals, uniforms)))
        self._draw = 0
        self._new_walk(BLOCK)

    def _next_draw(self) -> int:
        """The row of the block of sensor draws the next sample uses (refilled when used up)."""
        if self._draw >= BLOCK:
            self._refill()
        draw = self._draw
        self._draw = draw + 1
        return draw

    def _sample(self) -> Reading:
        x, th = self._true_position_angle()
        values = np.empty(4)
        self._sample_kernel(float(x), float(th), self._kp, self._noise_array, self._next_draw(), values)
        return self._injector.reading(self._t, values)
