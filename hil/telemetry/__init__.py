"""Telemetry over Zenoh: the daemon's publisher and command path, and the tools that read it
(monitor, record, plot, router, remote commands). Imports hil.common, hil.config and hil.core."""
