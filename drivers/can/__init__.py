"""The CAN backend: python-can for the bus, cantools for the DBC (``deploy/beam.dbc``).

Registered in :data:`hil.core.backend.BACKENDS` as ``"can"`` -> :func:`create_can_backend`.
"""

from __future__ import annotations

from drivers.can.backend import CanBackend, convert_bus_options, create_can_backend
from drivers.can.codec import CanFrameCodec, DecodedFrame

__all__ = ["CanBackend", "CanFrameCodec", "DecodedFrame", "convert_bus_options", "create_can_backend"]
