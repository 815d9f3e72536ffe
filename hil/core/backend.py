"""The backend contract: what every rig, real or simulated, looks like to the loop.

A backend is opened, read and written once per tick, put into its safe state and closed. Real
backends live in ``drivers/`` (CAN, serial); simulated ones in ``sim_backends/``. Implementations
register under a name and are imported lazily, python-can style, so that a daemon for a CAN rig
never imports pybullet and CI never needs a CAN adapter.
"""

from __future__ import annotations

import abc
import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np

from hil.common.errors import BackendError, UnknownBackendError
from hil.config.plugins import create_from_plugin, plugin_for


@dataclass(frozen=True)
class ChannelSpec:
    """One sensor or actuator channel.

    Attributes:
        name: channel name, unique within the backend (``ball_position_m``).
        unit: SI unit of the value (``m``, ``rad``, ``V``, ``1`` for flags).
        lo: lowest value the channel can report or accept, in ``unit``.
        hi: highest value, in ``unit``.
        safe: the value of an actuator in its safe state (ignored for sensors).
    """

    name: str
    unit: str
    lo: float
    hi: float
    safe: float = 0.0


@dataclass(frozen=True)
class BackendSpec:
    """Names, units and ranges of a backend's sensors and actuators, in the order of the arrays."""

    sensors: tuple[ChannelSpec, ...]
    actuators: tuple[ChannelSpec, ...]

    def sensor_index(self, name: str) -> int:
        """Index of sensor ``name`` in ``Reading.values``.

        Raises:
            KeyError: if there is no such sensor.
        """
        for i, s in enumerate(self.sensors):
            if s.name == name:
                return i
        raise KeyError(f"no sensor named {name!r} (have: {', '.join(s.name for s in self.sensors)})")

    def safe_command(self) -> Command:
        """The command that puts every actuator in its safe state."""
        return Command(np.array([a.safe for a in self.actuators], dtype=float), enable=False)


class Reading(NamedTuple):
    """What one ``read()`` returned (immutable; a NamedTuple because one is built every tick and a
    frozen dataclass costs three times as much to construct).

    Attributes:
        t: time of the sample on the loop's clock, s.
        values: one float per sensor in ``BackendSpec.sensors`` order; NaN where a value is missing.
        frame_age_s: age of the data at read time, s (0 for a fresh sample; when the sensors come in
            several messages, the age of the oldest of them; inf when nothing was ever received).
        faults: names of faults the backend itself reports (``"sensor_fault"``, ``"dropout"``, and
            from the drivers ``"stale"``, ``"link_down"``, ``"heartbeat_lost"``, ``"rig_fault"``,
            ``"rig_estop"``, ``"bus_error"``; see :data:`hil.core.safety.HALTING_FAULTS`).
    """

    t: float
    values: np.ndarray
    frame_age_s: float = 0.0
    faults: frozenset[str] = frozenset()


class Command(NamedTuple):
    """What one ``write()`` sends: one value per actuator, in ``BackendSpec.actuators`` order.

    ``enable=False`` asks the rig to disable its actuators (the safe state).
    """

    values: np.ndarray
    enable: bool = True


FaultKind = Literal["offset", "stuck", "dropout", "noise_burst", "frame_loss", "gain"]
FAULT_KINDS: tuple[str, ...] = ("offset", "stuck", "dropout", "noise_burst", "frame_loss", "gain")


@dataclass(frozen=True)
class Fault:
    """A fault to inject into a simulated backend.

    Attributes:
        kind: ``offset`` adds ``magnitude`` (sensor unit) to a sensor; ``stuck`` freezes it at the
            value it had when the fault began; ``dropout`` makes it NaN; ``noise_burst`` adds
            Gaussian noise of standard deviation ``magnitude``; ``frame_loss`` makes whole readings
            stale with probability ``magnitude`` (0..1); ``gain`` multiplies the simulated motor's
            gain by ``magnitude`` (> 0; a motor or amplifier changed: the rig, not its sensors,
            differs from the filter's model; the analytic beam only).
        sensor: sensor name, or None for ``frame_loss`` and ``gain`` (whole frames, the motor).
        start_s: backend time at which the fault begins, s.
        duration_s: how long it lasts, s (``inf`` for the rest of the run).
        magnitude: see ``kind``.
    """

    kind: FaultKind
    sensor: str | None = None
    start_s: float = 0.0
    duration_s: float = math.inf
    magnitude: float = 0.0

    def active(self, t: float) -> bool:
        """True while the fault is in force at backend time ``t`` (s)."""
        return self.start_s <= t < self.start_s + self.duration_s


class Backend(abc.ABC):
    """A rig as the loop sees it.

    ``open`` and ``close`` bracket use; ``close`` and ``safe`` are idempotent. ``open`` raises
    :class:`~hil.common.errors.BackendError` when the rig cannot be reached at all. After that, a real
    backend (``drivers/``) never raises from ``read`` or ``write`` for transport trouble: it returns
    at once from a cache its receiver thread fills, reports a lost link in ``Reading.faults``, and
    reconnects in the background; the loop's safety supervisor sends the safe command meanwhile.
    """

    spec: BackendSpec

    @abc.abstractmethod
    def open(self) -> None:
        """Connect to the rig. Raises BackendError if it cannot."""

    @abc.abstractmethod
    def read(self) -> Reading:
        """The newest sensor sample."""

    @abc.abstractmethod
    def write(self, command: Command) -> None:
        """Send an actuator command; the rig holds it until the next one."""

    @abc.abstractmethod
    def safe(self) -> None:
        """Put every actuator in its safe state (idempotent)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the rig after putting it in its safe state (idempotent)."""

    def __enter__(self) -> Backend:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SimulatedBackend(Backend):
    """A backend whose physics runs in this process.

    Simulated backends advance their physics to the injected clock's time at every ``read`` and
    ``write`` (so the same backend runs in real time and in lockstep), and additionally offer
    ``advance``, ``reset`` and fault injection.
    """

    @abc.abstractmethod
    def advance(self, dt_s: float) -> None:
        """Integrate the physics ``dt_s`` seconds forward with the held command."""

    @abc.abstractmethod
    def reset(self, seed: int | None = None) -> None:
        """Put the rig back in its initial state (simulation only; real rigs have no reset)."""

    @abc.abstractmethod
    def inject(self, fault: Fault) -> None:
        """Schedule a fault (see :class:`Fault`)."""

    @property
    @abc.abstractmethod
    def truth(self) -> dict[str, float]:
        """The true physical state, for tests and plots (never fed to a learner)."""


class RecordingEnded(Exception):  # not a HilError: the normal end of a replay, not a failure
    """Raised by ``read()`` of a backend that plays a recording (``sim_backends.replay``) once it has
    played every tick: the session stops with the stop reason ``recording_ended``."""


BackendFactory = Callable[..., Backend]

# name -> "module:attribute" of a factory ``f(config, *, clock, seed) -> Backend``; resolved on use
# so that importing hil never imports a transport library that this rig does not need.
BACKENDS: dict[str, str] = {
    "sim": "sim_backends:create_analytic",
    "bullet": "sim_backends.bullet:create_bullet",
    "can": "drivers.can:create_can_backend",
    "serial": "drivers.serial:create_serial_backend",
    "replay": "sim_backends.replay:create_replay",
}


def register_backend(name: str, target: str | BackendFactory) -> None:
    """Register a backend factory under ``name`` (``"module:attr"`` or a callable)."""
    if callable(target):
        _RESOLVED[name] = target
        BACKENDS[name] = f"{target.__module__}:{target.__qualname__}"
    else:
        BACKENDS[name] = target
        _RESOLVED.pop(name, None)


_RESOLVED: dict[str, BackendFactory] = {}


def resolve_backend(name: str) -> BackendFactory:
    """The factory registered as ``name``, importing its module on first use.

    Raises:
        UnknownBackendError: if nothing is registered under ``name``.
        BackendError: if the registered module cannot be imported.
    """
    if name in _RESOLVED:
        return _RESOLVED[name]
    try:
        target = BACKENDS[name]
    except KeyError:
        raise UnknownBackendError(
            f"no backend named {name!r} (registered: {', '.join(sorted(BACKENDS))})"
        ) from None
    module_name, _, attr = target.partition(":")
    try:
        factory: BackendFactory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise BackendError(f"backend {name!r} ({target}) cannot be loaded: {exc}") from exc
    _RESOLVED[name] = factory
    return factory


def create_backend(name: str, config: Any, **kwargs: Any) -> Backend:
    """Build the backend registered as ``name`` from its config section, or, when ``config`` is the
    section of an installed plugin (:mod:`hil.config.plugins`), with that plugin's factory.

    Raises:
        UnknownBackendError: if nothing is registered under ``name`` and no plugin defined ``config``.
        BackendError: if the backend cannot be created.
        PluginError: if a plugin's factory fails or returns no :class:`Backend`.
    """
    if plugin_for(config) is None:
        return resolve_backend(name)(config, **kwargs)
    backend: Backend = create_from_plugin(config, Backend, **kwargs)
    return backend


__all__ = [
    "BACKENDS",
    "FAULT_KINDS",
    "Backend",
    "BackendSpec",
    "ChannelSpec",
    "Command",
    "Fault",
    "FaultKind",
    "Reading",
    "RecordingEnded",
    "SimulatedBackend",
    "create_backend",
    "register_backend",
    "resolve_backend",
]
