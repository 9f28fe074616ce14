"""The SO-100 actuator's device layer: one interface over the servo bus, LeRobot and the simulator,
and the pure safety envelope in front of it. See docs/actuator.md.

Backends (fidex.service.actuator.feetech, .lerobot_backend, .sim_backend, .sim_world_backend) are imported on demand by
`open_device`, so importing this package needs neither a serial SDK nor LeRobot nor MuJoCo.
"""

from fidex.service.actuator.backends import BACKENDS, BackendError, open_device
from fidex.service.actuator.device import ArmDevice, DeviceError
from fidex.service.actuator.safety import OffsetCheck, SafeCommand, SafetyLimits, Watchdog, check_offsets, safe_command

__all__ = ["ArmDevice", "BACKENDS", "BackendError", "DeviceError", "OffsetCheck", "SafeCommand", "SafetyLimits",
           "Watchdog", "check_offsets", "open_device", "safe_command"]
