"""Teleop over UDP: the wire format and its authentication, the server thread, the client."""
