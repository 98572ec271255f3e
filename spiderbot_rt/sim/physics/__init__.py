"""MuJoCo physics behind the simulated servos and IMU (``sim.world: physics``; needs the ``physics``
extra). ``model``: the Spiderbot MJCF generated from robot/geometry.py and the binding of any MJCF to
the config's joints; ``world``: PhysicsWorld, stepped on the world clock."""
