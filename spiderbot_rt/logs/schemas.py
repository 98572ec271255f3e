"""JSON schemas of the logged and live channels (schema name = title).

Where Foxglove defines a message (``foxglove.JointStates``, ``foxglove.FrameTransforms``,
``foxglove.SceneUpdate``, ``foxglove.Log``) the channel uses it, in its JSON form (time = ``{sec, nsec}``,
field names as in Foxglove's published schemas), so Foxglove's panels understand it without
configuration. The rest are ``spiderbot.*`` schemas with every field typed. Numbers that can be missing
or non-finite are ``number|null`` (strict JSON: NaN is written as null); in Foxglove's messages, whose
numbers are not nullable, an unknown optional value is left out instead.

Log format version 2 (metadata ``format``): ``/joint_states`` became ``foxglove.JointStates`` (one object
per joint); counts and responded moved to ``/joint_raw``; ``/tf``, ``/markers`` and the robot model
(attachment ``robot.urdf``, topic ``/robot_description``) are new. Version 1 logs have no ``format``
metadata.
"""

FORMAT_VERSION = 2

NUM = {"type": "number"}
OPT_NUM = {"type": ["number", "null"]}
INT = {"type": "integer"}
STR = {"type": "string"}
BOOL = {"type": "boolean"}
OPT_ARR = {"type": ["array", "null"], "items": OPT_NUM}
ARR = {"type": "array", "items": OPT_NUM}
STRS = {"type": "array", "items": STR}
INTS = {"type": "array", "items": INT}
TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
    "required": ["sec", "nsec"]}
DURATION = {"type": "object", "title": "duration", "properties": {"sec": INT, "nsec": INT},
            "required": ["sec", "nsec"]}


def _obj(title, props, required=None, description=None):
    s = {"title": title, "type": "object", "properties": props,
         "required": list(props) if required is None else required}
    if description:
        s["description"] = description
    return s


def _xyz(title):
    return _obj(title, {"x": NUM, "y": NUM, "z": NUM})


VECTOR3 = _xyz("foxglove.Vector3")
QUATERNION = _obj("foxglove.Quaternion", {"x": NUM, "y": NUM, "z": NUM, "w": NUM})
POSE = _obj("foxglove.Pose", {"position": VECTOR3, "orientation": QUATERNION})
COLOR = _obj("foxglove.Color", {"r": NUM, "g": NUM, "b": NUM, "a": NUM})

# -- Foxglove's schemas, JSON form -------------------------------------------------------------------------
JOINT_STATES = _obj("foxglove.JointStates", {
    "timestamp": TIME,
    "joints": {"type": "array", "items": _obj("foxglove.JointState", {
        "name": STR, "position": NUM, "velocity": NUM, "acceleration": NUM, "effort": NUM},
        required=["name"])}},
    description="The state of a set of joints at a given time. effort is the servo's load, a signed "
                "fraction of its maximum torque (Feetech present_load), not N m. An unknown (non-finite) "
                "value is left out (the fields are optional).")
FRAME_TRANSFORM = _obj("foxglove.FrameTransform", {
    "timestamp": TIME, "parent_frame_id": STR, "child_frame_id": STR,
    "translation": VECTOR3, "rotation": QUATERNION})
FRAME_TRANSFORMS = _obj("foxglove.FrameTransforms", {"transforms": {"type": "array", "items": FRAME_TRANSFORM}})
_ANY_OBJS = {"type": "array", "items": {"type": "object"}}
ARROW = _obj("foxglove.ArrowPrimitive", {"pose": POSE, "shaft_length": NUM, "shaft_diameter": NUM,
                                         "head_length": NUM, "head_diameter": NUM, "color": COLOR})
SCENE_ENTITY = _obj("foxglove.SceneEntity", {
    "timestamp": TIME, "frame_id": STR, "id": STR, "lifetime": DURATION, "frame_locked": BOOL,
    "metadata": {"type": "array", "items": _obj("foxglove.KeyValuePair", {"key": STR, "value": STR})},
    "arrows": {"type": "array", "items": ARROW}, "cubes": _ANY_OBJS, "spheres": _ANY_OBJS,
    "cylinders": _ANY_OBJS, "lines": _ANY_OBJS, "triangles": _ANY_OBJS, "texts": _ANY_OBJS,
    "models": _ANY_OBJS})
SCENE_UPDATE = _obj("foxglove.SceneUpdate", {
    "deletions": {"type": "array", "items": _obj("foxglove.SceneEntityDeletion",
                                                  {"timestamp": TIME, "type": INT, "id": STR})},
    "entities": {"type": "array", "items": SCENE_ENTITY}})
LOG = _obj("foxglove.Log", {"timestamp": TIME, "level": {"type": "integer", "minimum": 0, "maximum": 5},
                            "message": STR, "name": STR, "file": STR, "line": {"type": "integer", "minimum": 0}})
ROBOT_DESCRIPTION = _obj("std_msgs/String", {"data": STR},
                         description="The robot's URDF (generated from spiderbot_rt.robot.geometry)")

# -- spiderbot's own ---------------------------------------------------------------------------------------
SCHEMAS = {
    "/joint_states": JOINT_STATES,
    "/joint_raw": _obj("spiderbot.JointRaw", {
        "timestamp": TIME, "tick": INT, "name": STRS, "counts": INTS,
        "responded": {"type": "array", "items": BOOL}, "error_bits": INTS, "load": OPT_ARR},
        description="Per-joint raw servo values, config joint order"),
    "/tf": FRAME_TRANSFORMS,
    "/imu": _obj("spiderbot.Imu", {"timestamp": TIME, "accel": ARR, "gyro": ARR, "temperature": OPT_NUM,
                                   "projected_gravity": ARR, "healthy": BOOL, "reason": STR, "samples": INT}),
    "/command": _obj("spiderbot.Command", {"timestamp": TIME, "vx": OPT_NUM, "vy": OPT_NUM, "wz": OPT_NUM,
                                           "mode": STR, "source": STR, "sequence": INT, "fresh": BOOL,
                                           "estop": BOOL, "tick": INT}),
    "/markers": SCENE_UPDATE,
    "/policy": _obj("spiderbot.Policy", {"timestamp": TIME, "observation": OPT_ARR, "terms": {"type": "object"},
                                         "action": OPT_ARR, "inference_ms": NUM, "active": BOOL, "tick": INT},
                    description="observation and action are null on ticks the policy did not run"),
    "/targets": _obj("spiderbot.Targets", {"timestamp": TIME, "name": STRS, "position": OPT_ARR,
                                           "counts": {"type": ["array", "null"], "items": INT},
                                           "tracking_error": OPT_ARR},
                     description="null when nothing was written this tick"),
    "/timing": _obj("spiderbot.Timing", {"timestamp": TIME, "tick": INT, "scheduled_ns": INT, "actual_ns": INT,
                                         "lateness_ms": NUM, "state": STR, "torque_on": BOOL,
                                         "phases_ms": {"type": "object", "additionalProperties": NUM},
                                         "overruns": INT, "battery_v": OPT_NUM}),
    "/state": _obj("spiderbot.State", {"timestamp": TIME, "tick": INT, "from": STR, "to": STR, "reason": STR,
                                       "faults": STRS}),
    "/servo_health": _obj("spiderbot.ServoHealth", {
        "timestamp": TIME, "battery_v": OPT_NUM,
        "bus_errors": {"type": "object", "additionalProperties": STR,
                       "description": "bus name -> why its port failed this tick"},
        "joints": {"type": "object", "additionalProperties": _obj("spiderbot.JointHealth", {
            "load": OPT_NUM, "voltage": OPT_NUM, "temperature": OPT_NUM, "error_bits": INT,
            "current_a": OPT_NUM, "torque_enable": {"type": "integer", "description": "-1: never read"},
            "read_tick": {"type": "integer", "description": "the robot read that last refreshed this joint"}})}}),
    "/log": LOG,
}
# -- physics runs only (logged through Recorder.extra_source, not in every log) ----------------------------
GROUND_TRUTH_TOPIC = "/sim/ground_truth"
CONTACTS_TOPIC = "/sim/contacts"
GROUND_TRUTH = _obj("spiderbot.sim.GroundTruth", {
    "timestamp": TIME, "simulation_only": {"type": "boolean", "const": True}, "physics_time_ns": INT,
    "base_position": ARR, "base_orientation": QUATERNION, "base_linear_velocity_world": ARR,
    "base_angular_velocity_body": ARR, "foot_name": STRS, "foot_contact": {"type": "array", "items": BOOL},
    "joint_name": STRS, "joint_torque": ARR, "joint_velocity": ARR, "joint_power": ARR,
    "mechanical_energy_j": OPT_NUM, "battery_current_a": OPT_NUM},
    description="SIMULATION ONLY: the physics world's own state, not a measurement (nothing on the robot "
                "can know it). Base pose in the world frame (m; orientation world <- base), linear velocity "
                "world frame (m/s), angular velocity base frame (rad/s); per joint (config order) the servo's "
                "applied torque (N m), velocity (rad/s) and mechanical power |tau qdot| (W); the energy "
                "integral since the world started (J); physics_time_ns = the world clock's time")

PER_TICK = ("/joint_states", "/joint_raw", "/imu", "/command", "/policy", "/targets", "/timing")
# in the log, /tf is written every 2nd tick and /markers when the command changes (recorder.py)
