"""The composition root: one sim/real choice from the config's ports and --sim, for every command."""

import dataclasses
import subprocess
import sys

import pytest

from spiderbot_rt import runtime
from spiderbot_rt.errors import SetupRefused


def _real(config):
    return config.with_ports({"left": "/dev/spiderbot/servo_left", "right": "/dev/spiderbot/servo_right"})


def test_the_ports_say_it_and_sim_switches_the_whole_description(config):
    assert runtime.is_simulated(config)                 # sim:// ports: the simulated robot
    real = _real(config)
    assert not runtime.is_simulated(real)
    assert runtime.is_simulated(real, sim=True)
    with runtime.open_io(real, sim=True) as io:
        assert io.simulated and io.world is not None
        assert {b.port for b in io.config.buses.values()} == {"sim://left", "sim://right"}
        assert io.config.imu.transport == "sim"
        robot = io.robot()                              # real code paths over the simulated wire
        assert all(robot.read().responded)
        assert io.imu_bus() is io.world.imu
    mixed = config.with_ports({"right": "/dev/ttyACM1"})
    with pytest.raises(SetupRefused, match="sim://"):
        runtime.is_simulated(mixed)


def test_simulated_imu_with_real_ports_keeps_the_buses_real(config):
    cfg = dataclasses.replace(_real(config), imu=dataclasses.replace(config.imu, transport="sim"))
    with runtime.open_io(cfg) as io:
        assert not io.simulated and io.world is None
        dev = io.imu(calibrated=False)                  # the simulated sensor, found by WHO_AM_I
        assert dev.whoami == config.sim.imu_whoami


def test_importing_the_simulator_registers_nothing_opening_a_simulated_robot_does():
    code = ("import serial, spiderbot_rt.sim, spiderbot_rt.sim.world, spiderbot_rt.sim.port\n"
            "assert 'spiderbot_rt.sim' not in serial.protocol_handler_packages, 'registered on import'\n"
            "from spiderbot_rt import runtime\n"
            "from spiderbot_rt.robot.config import load_config\n"
            f"io = runtime.open_io(load_config({repr(__import__('conftest').CONFIG)}), imu=False)\n"
            "assert 'spiderbot_rt.sim' in serial.protocol_handler_packages\n"
            "io.bus('left').close(); io.close()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_no_command_builds_the_simulated_world_itself():
    import pathlib
    cli = pathlib.Path(runtime.__file__).parent / "cli"
    offenders = [p.name for p in cli.glob("*.py") if "SimWorld(" in p.read_text()]
    assert not offenders, offenders
