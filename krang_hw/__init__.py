"""krang-hw: CAN drivers for Krang's AMC wheel drives and Silicon Sensing DMU IMU, with a
torque path that enforces limits and a command watchdog.

Frames, signs and units: docs/conventions.md.
"""

__version__ = "0.1.0"
