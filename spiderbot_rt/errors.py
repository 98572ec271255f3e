"""One exception root for everything the program expects to go wrong (python-can's ``CanError`` idea).

The CLI turns any ``SpiderbotError`` into one line and exit code 2; anything else is an internal error.
Each layer subclasses it (``feetech.errors.FeetechError``, ``imu.mpu6050.ImuError``, ...); the message is
written for the operator: what failed, where, and what to do.
"""


class SpiderbotError(Exception):
    """Root of every expected error."""
