"""Live view: the tick records over Foxglove's WebSocket protocol (optional extra ``live``: foxglove-sdk)."""
