"""Ground truth of a physics run for the log: SIMULATION ONLY (nothing on the robot can measure it).

``GroundTruthTap(world)`` is a ``TickObserver``: once per tick it takes ``world.ground_truth()`` (base
pose and velocity, foot contacts, joint torque, mechanical power |tau qdot| per joint, energy) and keeps
the latest snapshots in a bounded deque. ``snapshot(record)`` is that tick's snapshot, taken on first
use whichever observer asks first (the recorder runs before the tap in the loop's observer list), so
the physics is read once per tick.

The composition root (runtime.build) adds the tap to a physics run's observers and, when there is a
recorder, hands ``snapshot`` to ``Recorder.extra_source``: the log gets ``/sim/ground_truth``
(``spiderbot.sim.GroundTruth``, JSON, ``simulation_only: true``), ``world -> base_truth`` on ``/tf`` and
the foot contacts as markers on ``/sim/contacts`` (encoders in logs/encoding.py).
"""

from __future__ import annotations

from collections import deque

from ...logs.schemas import GROUND_TRUTH as SCHEMA
from ...logs.schemas import GROUND_TRUTH_TOPIC as TOPIC

__all__ = ["GroundTruthTap", "SCHEMA", "TOPIC"]


class GroundTruthTap:
    """TickObserver: the physics snapshot of each tick (the latest ``maxlen``), for a recorder or a bench."""

    def __init__(self, world, maxlen: int = 4096):
        self.world = world
        self.snapshots: deque = deque(maxlen=maxlen)   # (tick, GroundTruth)

    def on_start(self, session) -> None:
        self.snapshots.clear()

    def snapshot(self, record):
        """The ground truth at ``record``'s tick (its end: after the tick's bus traffic)."""
        if self.snapshots and self.snapshots[-1][0] == record.tick:
            return self.snapshots[-1][1]
        gt = self.world.ground_truth()
        self.snapshots.append((record.tick, gt))
        return gt

    def on_tick(self, record) -> None:
        self.snapshot(record)

    def on_stop(self, summary) -> None:
        pass
