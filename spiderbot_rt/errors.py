"""One exception root for everything the program expects to go wrong (python-can's ``CanError`` idea).

The CLI turns any ``SpiderbotError`` into one line and exit code 2; anything else is an internal error
(one line naming the log file that holds the traceback). Each layer subclasses it
(``feetech.errors.FeetechError``, ``imu.mpu6050.ImuError``, ``yamlsrc.ConfigError``, ...); the message is
written for the operator: what failed, where, and what to do. A message may hold several lines only when
each line is one problem (a config or calibration file with three bad keys gives three lines).
"""


class SpiderbotError(Exception):
    """Root of every expected error."""


class InputError(SpiderbotError, ValueError):
    """A file or argument the user gave cannot be used (not a log, out of range, wrong kind)."""


class SetupRefused(SpiderbotError):
    """The robot cannot be assembled as described (simulated and real parts mixed, a port in use)."""
