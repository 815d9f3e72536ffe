"""The rig emulator: a simulated rig in real time behind the real wire (``hil emulate``).

:mod:`.firmware` is what the rig's firmware does (watchdog, heartbeat state, wire faults);
:mod:`.links` speaks the ICDs (beam on CAN, gripper on serial); :mod:`.slcan_device` plays a USB-CAN
adapter on a pseudo-terminal; :mod:`.runner` runs it all in real time.
"""

from sim_backends.emulator.firmware import EmulatorFault, Firmware
from sim_backends.emulator.runner import Emulator, Transport

__all__ = ["Emulator", "EmulatorFault", "Firmware", "Transport"]
