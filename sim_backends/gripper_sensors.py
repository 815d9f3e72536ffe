"""The gripper's sensor model, shared by the analytic and the pybullet gripper (seed 001 section 2).

Slip from a roller encoder (the can's travel since the previous sample over the interval, with
noise while it moves, quantised, clipped), grip force from the finger's strain gauge (noise,
quantised, clipped to the sensor's range, plus the paper's force offset where the backend has one),
the finger gap (noise, quantised, clipped), the contact flag, the operator's crush button (pressed
while the force exceeds the crush force or the wall yielded since the previous sample) and the
dropped flag. Random numbers are drawn in blocks of ``BLOCK`` in a fixed order, so a seed gives the
same readings. The model itself is the sample of :func:`sim_backends.gripper_kernels.gripper_step`
(one implementation for both backends and both cores).
"""

from __future__ import annotations

from typing import Any

import numpy as np

import sim_backends.gripper_kernels as _k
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


def slot(i: int, doc: str) -> property:
    """An attribute kept as element ``i`` of the backend's state array ``_st`` (the kernel's
    ``S_*`` layout), read as a Python float (indexing gives a numpy scalar, slow to compute with)."""

    def get(self: Any) -> float:
        return self._st.item(i)

    def set_(self: Any, value: float) -> None:
        self._st[i] = value

    return property(get, set_, doc=doc)


class GripperSensorModel:
    """Mixin for a gripper backend; it provides ``_sensor_model``, ``_refill`` and ``_sample``.

    The state the sample reads and writes lives in ``_st`` (:mod:`sim_backends.gripper_kernels`'
    ``S_*`` layout): the sample's own (the previous sample's time, slip reading and deformation,
    the draws used) as the properties below; the backend keeps the rest there too, or writes it
    before :meth:`_sample` (the pybullet gripper: time, gap, force, deformation, roller, dropped).
    """

    _rng: np.random.Generator
    config: Any
    _injector: Any
    _st: np.ndarray
    _prm: np.ndarray
    _kernel: Any
    _normal_block: np.ndarray
    _pulses: np.ndarray
    _masses: np.ndarray

    _sample_t = slot(_k.S_SAMPLE_T, "backend time of the last sample, s")
    _slip_reading = slot(_k.S_SLIP_READING, "last slip reading, mm/s")
    _deform_sampled = slot(_k.S_DEFORM_SAMPLED, "deformation at the last sample, mm")

    def _sensor_model(self, prm: np.ndarray) -> None:
        """Set up the state array, the constants ``prm`` (``P_*``) and the kernel for the core
        selected now (:func:`hil.core.numerics.fast`; compiled, or loaded from numba's cache, now)."""
        from hil.core import numerics
        from learners import jit

        self._st = np.zeros(_k.S_SIZE)
        self._prm = prm
        self._normal_block = np.zeros((BLOCK, 3))
        self._pulses = np.zeros((0, 4))  # the experimenter's script, for a backend that advances
        self._masses = np.zeros((0, 2))  # by the kernel (a sample alone reads neither)
        self._kernel = jit.select(_k.gripper_step, numerics.fast())

    @property
    def _draw(self) -> int:
        """Draws of the normal block used so far."""
        return int(self._st.item(_k.S_DRAW))

    @_draw.setter
    def _draw(self, value: int) -> None:
        self._st[_k.S_DRAW] = value

    def _refill(self) -> None:
        self._normal_block = self._rng.standard_normal((BLOCK, 3))
        self._st[_k.S_DRAW] = 0.0

    def _sample(self) -> Reading:
        """The sensors now (the kernel advancing 0 s), through the fault injector."""
        st = self._st
        st[_k.S_DT] = 0.0
        st[_k.S_SAMPLE] = 1.0
        if st.item(_k.S_DRAW) >= BLOCK:
            self._refill()
        values = np.empty(6)
        self._kernel(st, self._prm, self._pulses, self._masses, self._normal_block, values)
        return self._injector.reading(st.item(_k.S_T), values)
