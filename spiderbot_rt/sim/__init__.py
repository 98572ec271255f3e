"""The simulator: byte-level Feetech firmware, a register-level MPU-6050 and the world that drives them.

It replaces only the lowest layer: a pyserial-compatible port (``sim://NAME``) and an smbus2-compatible
bus. Importing this package has no side effect: the ``sim://`` URL scheme is registered with pyserial when
a simulated bus is set up (``sim.port.enable_sim_urls``, called by ``runtime.open_io`` and ``register_bus``).
"""
