"""Ground truth of a physics run for the log: SIMULATION ONLY (nothing on the robot can measure it).

``GroundTruthTap(world)`` is a ``TickObserver``: on every tick it takes ``world.ground_truth()`` (base
pose and velocity, foot contacts, joint torque, mechanical power |tau qdot| per joint, energy) and keeps
the latest snapshots in a bounded deque. ``TOPIC``/``SCHEMA``/``message()`` are what an MCAP recorder
needs to write it on its own channel: ``/sim/ground_truth``, schema ``spiderbot.sim.GroundTruth`` (JSON,
Foxglove-compatible), one message per tick, log time = the tick's start.
"""

from __future__ import annotations

from collections import deque

TOPIC = "/sim/ground_truth"
_ARR = {"type": "array", "items": {"type": "number"}}
SCHEMA = {
    "title": "spiderbot.sim.GroundTruth",
    "description": "SIMULATION ONLY: physics ground truth, not a measurement",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "simulation_only": {"type": "boolean"},
        "base_position": _ARR, "base_orientation_wxyz": _ARR, "base_linear_velocity_world": _ARR,
        "base_angular_velocity_body": _ARR, "foot_contact": {"type": "array", "items": {"type": "boolean"}},
        "joint_name": {"type": "array", "items": {"type": "string"}}, "joint_torque": _ARR,
        "joint_velocity": _ARR, "joint_power": _ARR, "mechanical_energy_j": {"type": "number"},
        "battery_current_a": {"type": "number"},
    },
}


def message(gt, joint_names) -> dict:
    return {"timestamp": {"sec": gt.t_ns // 1_000_000_000, "nsec": gt.t_ns % 1_000_000_000},
            "simulation_only": True,
            "base_position": gt.base_pos.tolist(), "base_orientation_wxyz": gt.base_quat.tolist(),
            "base_linear_velocity_world": gt.base_lin_vel.tolist(),
            "base_angular_velocity_body": gt.base_ang_vel.tolist(), "foot_contact": list(gt.foot_contact),
            "joint_name": list(joint_names), "joint_torque": gt.joint_torque.tolist(),
            "joint_velocity": gt.joint_vel.tolist(), "joint_power": gt.joint_power.tolist(),
            "mechanical_energy_j": gt.energy_j, "battery_current_a": gt.battery_current_a}


class GroundTruthTap:
    """TickObserver: the physics snapshot of each tick (the latest ``maxlen``), for a recorder or a bench."""

    def __init__(self, world, maxlen: int = 4096):
        self.world = world
        self.snapshots: deque = deque(maxlen=maxlen)   # (tick, GroundTruth)

    def on_start(self, session) -> None:
        self.snapshots.clear()

    def on_tick(self, record) -> None:
        self.snapshots.append((record.tick, self.world.ground_truth()))

    def on_stop(self, summary) -> None:
        pass
