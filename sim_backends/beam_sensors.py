"""The beam's sensor model, shared by the analytic and the pybullet beam (docs/icd.md "The rigs").

Pressure-strip ball position with Gaussian noise and a fraction of outliers (the ball jumps),
quantised to the ADC step and clipped to the strip; potentiometer angle with noise, quantised; the
two end-contact switches. Random numbers are drawn in blocks of ``BLOCK`` (one numpy call per few
thousand ticks instead of three per tick), in a fixed order, so a seed gives the same readings.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.core.backend import BackendSpec, ChannelSpec, Reading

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
    """Mixin for a beam backend; it provides ``_refill``, ``_roughness`` and ``_sample``.

    The backend supplies ``_rng``, ``config.noise``, ``spec``, ``_end`` (m), ``_injector``, ``_t`` (s)
    and :meth:`_true_position_angle`.
    """

    end_contact_tol_m = 0.0
    """An end switch closes this close to the end stop, m (a simulated contact may not touch exactly)."""

    _rng: np.random.Generator
    config: Any
    spec: Any
    _end: float
    _injector: Any
    _t: float
    # Blocks of draws (_refill)
    _normals: list[list[float]]
    _uniforms: list[list[float]]
    _noise_array: np.ndarray
    _draw: int
    _walk: list[float]
    _walk_array: np.ndarray  # the same draws as _walk, for a compiled kernel
    _walk_i: int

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
        """The same draws as :meth:`_roughness`, as (block, first index) for a compiled kernel."""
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
        self._normals = normals.tolist()
        self._uniforms = uniforms.tolist()
        self._noise_array = np.hstack((normals, uniforms))  # the same draws, for a compiled kernel
        self._draw = 0
        self._new_walk(BLOCK)

    def _sample(self) -> Reading:
        noise = self.config.noise
        if self._draw >= BLOCK:
            self._refill()
        n_pos, n_ang = self._normals[self._draw]
        u_out, u_mag = self._uniforms[self._draw]
        self._draw += 1
        x, th = self._true_position_angle()
        pos = x + noise.position_sigma_m * n_pos
        if u_out < noise.outlier_probability:
            pos += (2.0 * u_mag - 1.0) * noise.outlier_max_m  # the ball jumps on the pressure strip
        ang = th + noise.angle_sigma_rad * n_ang
        q = noise.position_quantum_m
        if q > 0:
            pos = round(pos / q) * q
        q = noise.angle_quantum_rad
        if q > 0:
            ang = round(ang / q) * q
        lim = self.spec.sensors[POSITION].hi
        pos = min(max(pos, -lim), lim)
        tol = self.end_contact_tol_m
        left = 1.0 if x <= -self._end + tol else 0.0
        right = 1.0 if x >= self._end - tol else 0.0
        return self._injector.reading(self._t, np.array((pos, ang, left, right)))
