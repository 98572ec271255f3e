"""The simulator: byte-level Feetech firmware, a register-level MPU-6050 and the world that drives them.

It replaces only the lowest layer: a pyserial-compatible port (``sim://NAME``) and an smbus2-compatible
bus. Importing this package registers the ``sim://`` URL scheme with pyserial.
"""

import serial

if "spiderbot_rt.sim" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("spiderbot_rt.sim")
