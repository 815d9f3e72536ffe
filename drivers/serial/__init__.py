"""The gripper rig on a serial port: COBS frames with CRC-16 (docs/icd.md, gripper).

:mod:`drivers.serial.protocol` encodes and decodes the frames; :mod:`drivers.serial.backend` runs
them over pyserial behind hil's backend contract. Registered as ``"serial"`` in
:data:`hil.core.backend.BACKENDS`.

This package is named like pyserial's top-level ``serial``; its modules import pyserial with an
absolute ``import serial``, which names pyserial, never this package.
"""

from __future__ import annotations

from drivers.serial.backend import SerialBackend, create_serial_backend

__all__ = ["SerialBackend", "create_serial_backend"]
