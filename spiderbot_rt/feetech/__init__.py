"""Feetech serial-bus servos: the pure protocol (packets, tables, encodings) and the bus driver."""
