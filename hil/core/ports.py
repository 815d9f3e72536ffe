"""What the session needs of the layers above it, as protocols, so that the core never imports them.

:class:`hil.telemetry.publisher.Telemetry` is a :class:`TelemetrySink` and
:class:`hil.service.sdnotify.SystemdNotifier` a :class:`Notifier`; the CLI builds them and hands them to
:class:`hil.core.session.Session` (docs/architecture.md, "Layers").
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

from hil.core.control import CommandInbox

TickRow = tuple[
    float, int, list[float], list[float], float, float, float, bool, tuple[str, ...], float, float, str
]
"""One tick as the session hands it to its sinks: rig time t (s), tick index, the readings (the
backend's sensors, in order), the estimate (the filter's state, in order), the requested action
(V), the command written (V), the reinforcement, whether it failed, the supervisor's trips, the
lateness (us), the previous tick's compute time (us), the control mode."""


class TelemetrySink(Protocol):
    """Where a session publishes its ticks and events, and where remote commands arrive."""

    inbox: CommandInbox

    def describe(self, sensors: Sequence[tuple[str, str]], state: Sequence[tuple[str, str]]) -> None:
        """Name the entries of every later tick's ``obs`` (the backend's sensors) and ``filtered``
        (the estimate), each as (name, unit) in the lists' order; called once, before the first tick."""

    def publish_tick(self, row: TickRow) -> None:
        """Queue one tick (see :data:`TickRow`); never blocks the loop."""

    def publish(self, kind: str, payload: dict[str, Any]) -> None:
        """Queue an ``episode`` or ``event`` message."""

    def commands_alive(self) -> bool:
        """True while remote commands are answered (what the API's health check reports)."""


class Notifier(Protocol):
    """The service manager's readiness and watchdog protocol (systemd's sd_notify)."""

    watchdog_interval_s: float

    @property
    def enabled(self) -> bool: ...

    def ready(self, status: str = "") -> bool: ...

    def status(self, text: str) -> bool: ...

    def watchdog(self) -> bool: ...

    def stopping(self, status: str = "") -> bool: ...
