"""The robot: configuration, joints and calibration (radians <-> counts), and the hardware lifecycle."""
