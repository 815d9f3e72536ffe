"""The daemon's own sections: ``[lifecycle]``, ``[api]``, ``[telemetry]``, ``[checkpoint]``,
``[realtime]``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from hil.config.tomlconf import field_range


@dataclass(frozen=True)
class LifecycleConfig:
    """``[lifecycle]``: how the daemon's mode moves (inactive -> active -> fault | estop -> active)."""

    resume_after_fault: Literal["clear", "auto"] = "clear"
    """After a fault (link down, stale or implausible data, the rig's own fault state): ``clear``
    keeps the safe command until an operator clears it (HTTP ``POST /clear``, Zenoh ``cmd/clear``),
    even once the trouble is gone; ``auto`` resumes control by itself as soon as it is. An e-stop
    always needs a clear."""
    status_every_s: float = field(default=5.0, metadata=field_range(0.1, 3600.0))
    """How often the loop sends systemd a ``STATUS=`` line (under systemd only), s."""


@dataclass(frozen=True)
class ApiConfig:
    """``[api]``: the HTTP API and dashboard (aiohttp). Loopback by default: who may reach the rig's
    e-stop over the network is the site's decision (a reverse proxy, or ``host = "0.0.0.0"``)."""

    enabled: bool = True
    """Serve in real-time runs (``hil run --no-api`` turns it off; lockstep runs never serve)."""
    host: str = "127.0.0.1"
    port: int | None = field(default=None, metadata=field_range(0, 65535))
    """TCP port (0: any free port, printed at start). Unset: 8080 + the rig's port slot
    (:mod:`hil.config.ports`, docs/fleet.md), so that daemons on one host do not clash."""
    allowed_hosts: tuple[str, ...] = ()
    """Host names (beyond IP literals and ``localhost``) the dashboard's WebSocket accepts in the
    ``Host`` header, e.g. the name a reverse proxy serves it under. A name not listed is refused:
    that is what stops DNS rebinding."""


@dataclass(frozen=True)
class TelemetryConfig:
    """``[telemetry]``: the Zenoh session the daemon publishes on (docs/icd.md "Telemetry over Zenoh").

    The default is a peer listening on loopback only, on 7447 + the rig's port slot
    (:mod:`hil.config.ports`; 7447 for ``deploy/beam-sim.toml``, so ``hil monitor`` on the same
    machine sees it) and nothing is exposed to the network; a site points its rigs at its routers
    with ``mode = "client"`` and ``connect = ["tcp/router:7447"]`` (docs/fleet.md: many rigs on one
    host, one router).
    """

    enabled: bool = True
    """Publish in real-time runs (``hil run --no-telemetry`` turns it off; lockstep runs only publish
    with ``--telemetry``)."""
    mode: Literal["peer", "client"] = "peer"
    connect: tuple[str, ...] = ()
    """Zenoh endpoints to connect to (``tcp/10.0.0.2:7447``): routers, or peers."""
    listen: tuple[str, ...] | None = None
    """Endpoints to listen on (peers only): others connect here. Unset: a peer listens on
    ``tcp/127.0.0.1:(7447 + port slot)``, a client on nothing; ``[]``: nowhere."""
    multicast_scouting: bool = False
    """Zenoh's multicast discovery; off so that a daemon never sprays a lab network uninvited."""
    tls: dict[str, str] = field(default_factory=dict)
    """Passed through to Zenoh's ``transport/link/tls/<key>`` (``root_ca_certificate``,
    ``connect_certificate``, ``connect_private_key``, ``enable_mtls``, ...) for ``tls/`` endpoints."""
    queue_size: int = field(default=4096, metadata=field_range(16, 10_000_000))
    """Ticks of telemetry queued for the publisher thread; beyond it ticks are dropped and counted."""
    token_file: str | None = None
    """File with the token remote commands must carry (mode 0600); without it commands are refused.
    ``{rig_id}`` is replaced (``/etc/hil/{rig_id}.token``: each rig its own token)."""


@dataclass(frozen=True)
class CheckpointConfig:
    """``[checkpoint]``: where and how often learned state is saved."""

    directory: str = "var/checkpoints/{rig_id}"
    """Relative paths are taken from the current directory; ``{rig_id}`` is replaced."""
    every_s: float = field(default=60.0, metadata=field_range(0.0, 1e9, lo_open=True))
    """Loop time between periodic checkpoints (virtual time in lockstep)."""
    keep: int = field(default=3, metadata=field_range(1, 1000))

    def path(self, rig_id: str) -> Path:
        return Path(self.directory.replace("{rig_id}", rig_id))


@dataclass(frozen=True)
class RealtimeConfig:
    """``[realtime]``: how punctual the loop is on real time (ignored in lockstep).

    The loop sleeps with the OS timer until ``spin_us`` before each deadline and then spins on the
    clock, because the timer's wake-up jitter (50-500 us on a VM) is what sets lateness otherwise.
    The scheduling, affinity and memory locking apply to the loop's thread only (the telemetry,
    HTTP and learner threads are started before and stay SCHED_OTHER); each is tried and, where the
    process is not permitted, one warning says so and the loop runs without it.
    """

    spin_us: float = field(default=400.0, metadata=field_range(0.0, 100_000.0))
    """Sleep until this long before each deadline, then busy-wait (0: sleep only), us."""
    spin_needs_realtime: bool = True
    """Spin only when the loop's thread runs SCHED_FIFO/SCHED_RR (from ``sched_fifo_priority`` or
    the systemd unit). Under the normal scheduler a spinning thread spends its fair share and is
    then preempted for a whole time slice: measured on a loaded 2-core VM at 17 ms, lateness p99
    4.1 ms spinning vs 2.3 ms sleeping."""
    sched_fifo_priority: int = field(default=0, metadata=field_range(0, 99))
    """SCHED_FIFO priority of the loop thread (0: leave the scheduling alone; under systemd the unit
    sets it for the whole process instead)."""
    cpu_affinity: tuple[int, ...] = ()
    """CPUs the loop thread may run on (empty: any)."""
    mlockall: bool = False
    """Lock all current and future memory (no page faults in the loop); needs CAP_IPC_LOCK or a
    large enough RLIMIT_MEMLOCK."""
    gc_freeze: bool = True
    """After start-up, move every object to the permanent generation (gc.freeze) and stop
    automatic collection; young generations are collected in the slack after a tick instead."""
    gc_slack_us: float = field(default=3000.0, metadata=field_range(0.0, 1e7))
    """Collect garbage only when at least this much time is left before the next deadline, us."""
    gil_switch_us: float = field(default=200.0, metadata=field_range(0.0, 100_000.0))
    """Python's GIL switch interval while the loop runs (0: leave the default 5000 us): how long
    the loop's thread can wait for another thread to hand over the interpreter, us."""
