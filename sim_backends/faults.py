"""Fault injection shared by the simulated backends (the backend contract's ``inject``).

A simulator samples its sensors into an array and hands it to :class:`FaultInjector`, which applies
whatever faults are active at that time and returns the :class:`~hil.core.backend.Reading`: offsets,
stuck values, dropouts (NaN), noise bursts, and lost frames (the previous reading again, older).
"""

from __future__ import annotations

import math

import numpy as np

from hil.core.backend import BackendSpec, Fault, Reading


class FaultInjector:
    """The faults scheduled into one simulated backend, and the state they need.

    Args:
        spec: the backend's channels (faults name sensors).
        rng: randomness of frame loss and noise bursts (the simulator's generator).
    """

    def __init__(self, spec: BackendSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self.rng = rng
        self.faults: list[Fault] = []
        self._stuck: dict[int, float] = {}
        self.reset(0.0)

    def reset(self, t: float) -> None:
        """Forget the last reading and stuck values (the schedule stays)."""
        self._last_values: np.ndarray | None = None
        self._last_t = t
        self._stuck.clear()

    def inject(self, fault: Fault) -> None:
        """Schedule ``fault``.

        Raises:
            ValueError: if a per-sensor fault names no sensor, or for a ``gain`` fault (the motor is
                the simulator's own physics: a simulator that models one takes it before this).
            KeyError: if it names a sensor the backend does not have.
        """
        if fault.kind == "gain":
            raise ValueError("a gain fault changes the analytic beam's motor; this simulator has none")
        if fault.kind != "frame_loss":
            if fault.sensor is None:
                raise ValueError(f"fault {fault.kind!r} needs a sensor name")
            self.spec.sensor_index(fault.sensor)
        self.faults.append(fault)

    def reading(self, t: float, values: np.ndarray) -> Reading:
        """The reading at backend time ``t`` of the sampled ``values`` (modified in place)."""
        if not self.faults:
            self._last_values, self._last_t = values, t
            return Reading(t, values)
        active: set[str] = set()
        for f in self.faults:
            if not f.active(t):
                if f.kind == "stuck" and f.sensor is not None:
                    self._stuck.pop(self.spec.sensor_index(f.sensor), None)
                continue
            active.add(f.kind)
            if f.kind == "frame_loss":
                if self._last_values is not None and self.rng.random() < f.magnitude:
                    return Reading(self._last_t, self._last_values, t - self._last_t, frozenset(active))
                continue
            i = self.spec.sensor_index(f.sensor or "")
            if f.kind == "offset":
                values[i] += f.magnitude
            elif f.kind == "stuck":
                values[i] = self._stuck.setdefault(i, values[i])
            elif f.kind == "dropout":
                values[i] = math.nan
            elif f.kind == "noise_burst":
                values[i] += f.magnitude * float(self.rng.standard_normal())
        self._last_values, self._last_t = values, t
        return Reading(t, values, 0.0, frozenset(active))
