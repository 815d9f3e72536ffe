"""Which TCP ports a rig's daemon serves on when its config does not name them (docs/fleet.md).

Several daemons on one host must not reach for the same HTTP port or Zenoh listen endpoint. Each rig
has a *port slot* ``s`` in ``[0, SLOTS)``: its HTTP API defaults to ``HTTP_BASE + s`` (8080-8679) and,
as a Zenoh peer, it listens on ``tcp/127.0.0.1:(ZENOH_BASE + s)`` (7447-8046). The two ranges are
disjoint, so no rig's HTTP port is another's Zenoh port.

- ``[api] port`` and ``[telemetry] listen``, when set, are used as written (0: any free port).
- Otherwise ``[rig] port_slot`` gives the slot: a site with several rigs on a host numbers them
  (1, 2, ... 16): no two can clash.
- Otherwise the slot is derived from the rig id, ``1 + crc32(id) mod (SLOTS - 1)``: stable across
  restarts, hosts and Python versions (unlike ``hash()``), never slot 0 (the quick-start rig's
  ``deploy/beam-sim.toml`` sets slot 0: 8080 and 7447, what ``make run`` and the README show).
  Derived slots of different ids can still coincide (16 ids: about 18 %); that clash is refused at
  start with one line that says which port and what to set, and every shipped config's derived
  ports are distinct (tests/hil/config/test_ports.py).
"""

from __future__ import annotations

import zlib
from typing import Protocol


# What of a config the ports depend on (hil.config.HilConfig has it; hil.config imports this module,
# so it is named by shape, not imported).
class _Rig(Protocol):
    @property
    def id(self) -> str: ...
    @property
    def port_slot(self) -> int | None: ...


class _Api(Protocol):
    @property
    def port(self) -> int | None: ...


class _Telemetry(Protocol):
    @property
    def mode(self) -> str: ...
    @property
    def listen(self) -> tuple[str, ...] | None: ...


class HilConfig(Protocol):
    """The sections of :class:`hil.config.HilConfig` the ports come from."""

    @property
    def rig(self) -> _Rig: ...
    @property
    def api(self) -> _Api: ...
    @property
    def telemetry(self) -> _Telemetry: ...


HTTP_BASE = 8080
ZENOH_BASE = 7447
SLOTS = 600
"""Slots 0..599: HTTP 8080-8679 and Zenoh 7447-8046 stay apart (8046 < 8080)."""


def derived_slot(rig_id: str) -> int:
    """The slot of a rig whose config sets none: ``1 + crc32(rig_id) mod (SLOTS - 1)``, in 1..599."""
    return 1 + zlib.crc32(rig_id.encode("utf-8")) % (SLOTS - 1)


def port_slot(config: HilConfig) -> int:
    """The rig's slot: ``[rig] port_slot`` if set, else :func:`derived_slot` of its id."""
    slot = config.rig.port_slot
    return derived_slot(config.rig.id) if slot is None else slot


def api_port(config: HilConfig) -> int:
    """The HTTP API's TCP port: ``[api] port`` if set (0: any free one), else ``HTTP_BASE + slot``."""
    port = config.api.port
    return HTTP_BASE + port_slot(config) if port is None else port


def zenoh_listen(config: HilConfig) -> tuple[str, ...]:
    """The Zenoh endpoints the daemon listens on: ``[telemetry] listen`` if set; else, for a peer,
    ``tcp/127.0.0.1:(ZENOH_BASE + slot)`` (loopback only), and for a client nothing (a client does
    not listen)."""
    listen = config.telemetry.listen
    if listen is not None:
        return listen
    if config.telemetry.mode != "peer":
        return ()
    return (f"tcp/127.0.0.1:{ZENOH_BASE + port_slot(config)}",)


def origin(config: HilConfig, key: str) -> str:
    """Where a port came from, for the start-up line that refuses it: ``key`` is ``api.port`` or
    ``telemetry.listen``."""
    explicit = config.api.port if key == "api.port" else config.telemetry.listen
    if explicit is not None:
        return f"set by {key}"
    if config.rig.port_slot is not None:
        return f"from rig.port_slot = {config.rig.port_slot}"
    return f"derived from rig id {config.rig.id!r} (slot {derived_slot(config.rig.id)})"
