"""The daemon as a service: the HTTP API and dashboard, systemd notification, real-time scheduling.
Imports everything below it, never hil.experiments or hil.cli."""
