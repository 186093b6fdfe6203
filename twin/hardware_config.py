"""Scenario section for hardware-in-the-loop (real I/O or the emulator)."""

import dataclasses as dc


@dc.dataclass
class HardwareConfig:
    # Serial device of the tactile sensor (a pseudo-terminal when the emulator serves it).
    sensor_device: str = ""
    sensor_baud: int = 115200
    # Arm controller TCP endpoint. Loopback only unless allow_remote is set.
    arm_host: str = "127.0.0.1"
    arm_port: int = 30010
    allow_remote: bool = False
    # Every blocking read is bounded (s).
    read_timeout: float = 2.0
    motion_timeout: float = 10.0
