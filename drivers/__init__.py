"""Real transports behind hil's backend contract (``hil.core.backend``).

* :mod:`drivers.can` -- a rig on a CAN bus through python-can (any interface) and a cantools DBC;
  the DBC-signal-to-sensor mapping lives in the rig config (``deploy/beam-can.toml``).
* :mod:`drivers.serial` -- the gripper's serial ICD through pyserial: COBS frames with CRC-16.
* :mod:`drivers.crc`, :mod:`drivers.cobs` -- the ICDs' CRCs and framing, shared with the emulator.

Both backends return at once from a cache their receiver thread fills, report link trouble in
``Reading.faults`` instead of raising, and reconnect in the background with back-off.
"""
