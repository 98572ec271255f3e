"""IMU: the MPU-6050 driver over any smbus2-shaped register interface, transports, attitude filter."""
