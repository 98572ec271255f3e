"""Running as a systemd service: sd_notify and the watchdog, doctor, install."""
