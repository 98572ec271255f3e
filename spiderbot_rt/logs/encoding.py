"""Tick records -> channel messages, as pure functions: ``TickEncoder.encode(record, t_ns)`` returns a
list of ``(topic, message dict)`` and changes nothing, so the MCAP recorder, the live server (or a
writer process) can call it from any thread on records the loop has already handed over.

The messages follow the schemas in :mod:`.schemas`: Foxglove's own (``foxglove.JointStates``,
``foxglove.FrameTransforms``, ``foxglove.SceneUpdate``, ``foxglove.Log``) where one exists, and
``spiderbot.*`` JSON schemas otherwise. Every message is strict JSON: non-finite numbers become
``null`` (``dumps`` refuses NaN rather than writing a token other readers reject).
"""

from __future__ import annotations

import json
import math

import numpy as np

from .schemas import FORMAT_VERSION  # noqa: F401  re-exported for readers

WORLD_FRAME = "world"
BASE_FRAME = "base"
TRUTH_FRAME = "base_truth"   # physics runs: the base where the simulator has it (simulation only)


def stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def num(x):
    """A finite float, or None (JSON null) for NaN/inf/None."""
    if x is None:
        return None
    x = float(x)
    return round(x, 6) if math.isfinite(x) else None


def nums(a) -> list | None:
    """A list of finite floats (6 decimals), None for each NaN/inf; None for no array."""
    if a is None:
        return None
    v = np.round(np.asarray(a, dtype=float), 6)
    if np.isfinite(v).all():
        return v.tolist()
    return [x if math.isfinite(x) else None for x in v.tolist()]


def dumps(msg: dict) -> bytes:
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def attitude_quaternion(projected_gravity) -> tuple[float, float, float, float]:
    """q_world_base (x, y, z, w) from gravity in the body frame, (0, 0, -1) when level: roll and pitch
    as the IMU sees them, yaw 0 (an IMU without a magnetometer has no heading)."""
    gx, gy, gz = (float(v) for v in projected_gravity)
    if not all(math.isfinite(v) for v in (gx, gy, gz)) or (gx * gx + gy * gy + gz * gz) < 1e-12:
        return (0.0, 0.0, 0.0, 1.0)
    roll = math.atan2(-gy, -gz)
    pitch = math.atan2(gx, math.hypot(gy, gz))
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    return (sr * cp, cr * sp, -sr * sp, cr * cp)


def _joints(names, position, velocity, effort) -> list[dict]:
    """foxglove.JointState per joint: its numbers are optional fields, so an unknown one (NaN) is left out."""
    out = []
    for i, (p, v) in enumerate(zip(nums(position), nums(velocity))):
        j = {"name": names[i]}
        if p is not None:
            j["position"] = p
        if v is not None:
            j["velocity"] = v
        e = effort[i] if effort else None
        if e is not None:
            j["effort"] = e
        out.append(j)
    return out


def _transform(t: dict, parent: str, child: str, xyz, q) -> dict:
    return {"timestamp": t, "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": num(xyz[0]), "y": num(xyz[1]), "z": num(xyz[2])},
            "rotation": {"x": num(q[0]), "y": num(q[1]), "z": num(q[2]), "w": num(q[3])}}


def _pose(xyz=(0.0, 0.0, 0.0), q=(0.0, 0.0, 0.0, 1.0)) -> dict:
    return {"position": {"x": xyz[0], "y": xyz[1], "z": xyz[2]},
            "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}


def _entity(t: dict, frame: str, eid: str, **primitives) -> dict:
    e = {"timestamp": t, "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": True, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[kind] = primitives.get(kind, [])
    return e


class TickEncoder:
    """Encodes one session's records. Built once in ``on_start`` from the ``SessionInfo`` (joint names,
    observation terms) and, when given, the robot model (forward kinematics for ``/tf``)."""

    def __init__(self, session, model=None):
        self.names = list(session.joint_names)
        self.terms = {k: list(v) for k, v in session.observation_terms.items()}
        self.model = model
        self.base_height = getattr(model, "standing_height", 0.0) if model is not None else 0.0
        self._static: dict = {}

    # -- per tick -------------------------------------------------------------------------------------
    def encode(self, r, t_ns: int, topics=None, *, health: bool = False) -> list[tuple[str, dict]]:
        """The messages of one tick, stamped ``t_ns``. ``topics`` (a set) limits the output (the live
        server encodes only what is due and subscribed); ``health`` adds ``/servo_health``."""
        out = []
        t = stamp(t_ns)
        want = (lambda k: True) if topics is None else topics.__contains__
        imu, js, cmd = r.imu, r.joints, r.command
        loads = [h.load for h in js.health.values()] if js is not None and js.health else None
        if want("/joint_states") and js is not None:
            pos, vel = js.position, js.velocity
            out.append(("/joint_states", {"timestamp": t, "joints": _joints(self.names, pos, vel, nums(loads))}))
        if want("/joint_raw") and js is not None:
            out.append(("/joint_raw", {"timestamp": t, "tick": r.tick, "name": self.names,
                                       "counts": [int(c) for c in js.counts],
                                       "responded": [bool(x) for x in js.responded],
                                       "error_bits": [int(b) for b in js.error_bits],
                                       "load": nums(loads)}))
        if want("/tf") and imu is not None:
            out.append(("/tf", self.transforms(r, t)))
        if want("/imu") and imu is not None:
            out.append(("/imu", {"timestamp": t, "accel": nums(imu.accel), "gyro": nums(imu.gyro),
                                 "temperature": num(imu.temperature_c),
                                 "projected_gravity": nums(imu.projected_gravity),
                                 "healthy": bool(imu.healthy), "reason": imu.reason,
                                 "samples": int(imu.samples)}))
        if want("/command") and cmd is not None:
            out.append(("/command", {"timestamp": t, "vx": num(cmd.vx), "vy": num(cmd.vy), "wz": num(cmd.wz),
                                     "mode": cmd.mode, "source": cmd.source, "sequence": int(cmd.sequence),
                                     "fresh": bool(cmd.fresh), "estop": bool(cmd.estop),
                                     "tick": r.tick}))
        if want("/markers") and cmd is not None:
            out.append(("/markers", self.command_arrow(cmd, t)))
        if want("/policy"):
            out.append(("/policy", {"timestamp": t, "observation": nums(r.observation), "terms": self.terms,
                                    "action": nums(r.action), "inference_ms": r.inference_ns / 1e6,
                                    "active": r.observation is not None, "tick": r.tick}))
        if want("/targets"):
            out.append(("/targets", {"timestamp": t, "name": self.names, "position": nums(r.targets),
                                     "counts": None if r.sent_counts is None else
                                     [int(c) for c in r.sent_counts],
                                     "tracking_error": nums(r.tracking_error)}))
        if want("/timing"):
            out.append(("/timing", {"timestamp": t, "tick": r.tick, "scheduled_ns": r.scheduled_ns,
                                    "actual_ns": r.t_ns, "lateness_ms": r.lateness_ns / 1e6,
                                    "state": r.state, "torque_on": bool(r.torque_on),
                                    "phases_ms": {k: v / 1e6 for k, v in r.phases_ns.items()},
                                    "overruns": r.overruns, "battery_v": num(r.battery_v)}))
        if want("/state") and r.transitions:
            out += self.states(t_ns, r.transitions, r.faults)
        if health and want("/servo_health") and js is not None:
            out.append(("/servo_health", {"timestamp": t, "battery_v": num(r.battery_v),
                                          "bus_errors": dict(getattr(js, "bus_errors", None) or {}), "joints": {
                n: {"load": num(h.load), "voltage": num(h.voltage), "temperature": num(h.temperature),
                    "error_bits": int(h.error_bits), "current_a": num(getattr(h, "current_a", float("nan"))),
                    "torque_enable": int(getattr(h, "torque_enable", -1)), "read_tick": int(getattr(h, "tick", 0))}
                for n, h in js.health.items()}}))
        return out

    def transforms(self, r, t: dict) -> dict:
        """world -> base from the attitude estimate (roll, pitch; yaw 0; the nominal standing height),
        base -> every link by forward kinematics of the measured joint positions."""
        q = attitude_quaternion(r.imu.projected_gravity)
        tfs = [_transform(t, WORLD_FRAME, BASE_FRAME, (0.0, 0.0, self.base_height), q)]
        if self.model is not None and r.joints is not None:
            # the translations never change: one shared (read-only) dict each, built once
            static = self._static
            for (parent, child, xyz, (x, y, z, w)) in self.model.link_transforms(r.joints.position):
                trans = static.get(child)
                if trans is None:
                    trans = static[child] = {"x": num(xyz[0]), "y": num(xyz[1]), "z": num(xyz[2])}
                tfs.append({"timestamp": t, "parent_frame_id": parent, "child_frame_id": child,
                            "translation": trans,
                            "rotation": {"x": round(x, 6), "y": round(y, 6), "z": round(z, 6), "w": round(w, 6)}})
        return {"transforms": tfs}

    @staticmethod
    def command_arrow(cmd, t: dict) -> dict:
        """The commanded planar velocity as an arrow on the base (length = speed, m/s -> m), yaw rate
        as its colour; a stale command is grey."""
        speed = math.hypot(cmd.vx, cmd.vy)
        yaw = math.atan2(cmd.vy, cmd.vx) if speed > 1e-9 else 0.0
        q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        colour = ({"r": 0.2, "g": 0.8, "b": 0.2, "a": 1.0} if cmd.fresh else
                  {"r": 0.5, "g": 0.5, "b": 0.5, "a": 0.6})
        arrow = {"pose": _pose((0.0, 0.0, 0.05), q), "shaft_length": max(speed, 1e-3),
                 "shaft_diameter": 0.01, "head_length": 0.03, "head_diameter": 0.025, "color": colour}
        return {"deletions": [], "entities": [_entity(t, BASE_FRAME, "command", arrows=[arrow])]}

    # -- not per tick ---------------------------------------------------------------------------------
    @staticmethod
    def states(t_ns: int, transitions, faults) -> list[tuple[str, dict]]:
        t = stamp(t_ns)
        return [("/state", {"timestamp": t, "tick": tr.tick, "from": tr.old, "to": tr.new, "reason": tr.reason,
                            "faults": list(faults)}) for tr in transitions]

    @staticmethod
    def log(t_ns: int, level: int, message: str, name: str, file: str, line: int) -> tuple[str, dict]:
        return ("/log", {"timestamp": stamp(t_ns), "level": level, "message": message, "name": name,
                         "file": file, "line": line})


# -- simulation only: a physics world's ground truth (logged via Recorder.extra_source) ---------------------
# ``gt`` is a snapshot with the fields of sim/physics/world.py GroundTruth (duck-typed: logs/ does not
# import the simulator). Pure functions, like TickEncoder's.

def ground_truth(gt, t_ns: int, joint_names=(), foot_names=()) -> dict:
    """``/sim/ground_truth`` (schema ``spiderbot.sim.GroundTruth``), marked simulation-only."""
    w, x, y, z = (float(v) for v in gt.base_quat)
    return {"timestamp": stamp(t_ns), "simulation_only": True, "physics_time_ns": int(gt.t_ns),
            "base_position": nums(gt.base_pos),
            "base_orientation": {"x": num(x), "y": num(y), "z": num(z), "w": num(w)},
            "base_linear_velocity_world": nums(gt.base_lin_vel), "base_angular_velocity_body": nums(gt.base_ang_vel),
            "foot_name": list(foot_names)[:len(gt.foot_contact)], "foot_contact": [bool(c) for c in gt.foot_contact],
            "joint_name": list(joint_names), "joint_torque": nums(gt.joint_torque),
            "joint_velocity": nums(gt.joint_vel), "joint_power": nums(gt.joint_power),
            "mechanical_energy_j": num(gt.energy_j), "battery_current_a": num(gt.battery_current_a)}


def ground_truth_transforms(gt, t_ns: int) -> dict:
    """A ``/tf`` message (foxglove.FrameTransforms) with ``world -> base_truth``: the simulator's base pose,
    beside the attitude estimate's ``world -> base``."""
    w, x, y, z = (float(v) for v in gt.base_quat)
    return {"transforms": [_transform(stamp(t_ns), WORLD_FRAME, TRUTH_FRAME, gt.base_pos, (x, y, z, w))]}


CONTACT = {"r": 1.0, "g": 0.55, "b": 0.0, "a": 0.9}
SWING = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 0.25}


def contact_markers(gt, t_ns: int, foot_names=()) -> dict | None:
    """``/sim/contacts`` (foxglove.SceneUpdate): a sphere on each foot link (``{leg}_foot``), orange when
    the physics has it touching the ground, faint grey in swing. None for a model without named feet."""
    if not gt.foot_contact:
        return None
    t = stamp(t_ns)
    ents = []
    for leg, touching in zip(foot_names, gt.foot_contact):
        sphere = {"pose": _pose(), "size": {"x": 0.04, "y": 0.04, "z": 0.04},
                  "color": CONTACT if touching else SWING}
        ents.append(_entity(t, f"{leg}_foot", f"contact/{leg}", spheres=[sphere]))
    return {"deletions": [], "entities": ents}
