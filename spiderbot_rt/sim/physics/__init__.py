"""MuJoCo physics behind the simulated servos and IMU (``sim.world: physics``; needs the ``physics``
extra).

* ``model``: the Spiderbot MJCF generated from robot/geometry.py, and the binding of any MJCF (ours or a
  user's, through ``sim.physics_joint_map`` / ``sim.physics_imu_site``) to the config's joints;
* ``world``: ``PhysicsWorld``, a SimWorld whose body is the MuJoCo model, stepped on the world clock;
  ``ground_truth()`` per tick (simulation only);
* ``parity``: ``ParityCheck``, the runtime's observation vs mjlab's terms from the physics state;
* ``truth``: ``GroundTruthTap`` (a TickObserver; the runtime logs its snapshots on ``/sim/ground_truth``).
"""
