"""JSON schemas of the logged channels (schema name = title; Foxglove-compatible)."""

NUM = {"type": "number"}
ARR = {"type": "array", "items": {"type": "number"}}
STRS = {"type": "array", "items": {"type": "string"}}
TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}


def _obj(title, props):
    return {"title": title, "type": "object", "properties": props}


SCHEMAS = {
    "/imu": _obj("spiderbot.Imu", {"timestamp": TIME, "accel": ARR, "gyro": ARR, "temperature": NUM,
                                   "projected_gravity": ARR, "healthy": {"type": "boolean"},
                                   "reason": {"type": "string"}, "samples": NUM}),
    "/joint_states": _obj("spiderbot.JointStates", {"timestamp": TIME, "name": STRS, "position": ARR,
                                                    "velocity": ARR, "load": ARR, "counts": ARR,
                                                    "responded": {"type": "array"}}),
    "/command": _obj("spiderbot.Command", {"timestamp": TIME, "vx": NUM, "vy": NUM, "wz": NUM,
                                           "mode": {"type": "string"}, "source": {"type": "string"},
                                           "sequence": NUM, "fresh": {"type": "boolean"}}),
    "/policy": _obj("spiderbot.Policy", {"timestamp": TIME, "observation": ARR, "terms": {"type": "object"},
                                         "action": ARR, "inference_ms": NUM, "active": {"type": "boolean"}}),
    "/targets": _obj("spiderbot.Targets", {"timestamp": TIME, "name": STRS, "position": ARR, "counts": ARR}),
    "/timing": _obj("spiderbot.Timing", {"timestamp": TIME, "tick": NUM, "scheduled_ns": NUM,
                                         "actual_ns": NUM, "lateness_ms": NUM, "phases_ms": {"type": "object"},
                                         "overruns": NUM}),
    "/state": _obj("spiderbot.State", {"timestamp": TIME, "tick": NUM, "from": {"type": "string"},
                                       "to": {"type": "string"}, "reason": {"type": "string"}, "faults": STRS}),
    "/servo_health": _obj("spiderbot.ServoHealth", {"timestamp": TIME, "joints": {"type": "object"},
                                                    "buses": {"type": "object"}}),
    "/log": {"title": "foxglove.Log", "type": "object", "properties": {
        "timestamp": TIME, "level": {"type": "integer"}, "message": {"type": "string"},
        "name": {"type": "string"}, "file": {"type": "string"}, "line": {"type": "integer"}}},
}
PER_TICK = ("/imu", "/joint_states", "/command", "/policy", "/targets", "/timing")
