"""pyserial URL handler for ``sim://`` (found through ``serial.protocol_handler_packages``)."""

from .port import SimSerial as Serial  # noqa: F401
