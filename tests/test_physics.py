"""The physics world (MuJoCo) behind the byte-level servos and the register-level IMU, on the simulated
clock: standing, walking, turning, a push that trips the tilt fault, sim2sim parity, a user MJCF."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from spiderbot_rt import runtime  # noqa: E402
from spiderbot_rt.control.loop import Command, FixedCommand  # noqa: E402
from spiderbot_rt.control.safety import State  # noqa: E402
from spiderbot_rt.robot import geometry as G  # noqa: E402
from spiderbot_rt.robot.config import load_config  # noqa: E402
from spiderbot_rt.sim.physics.model import PhysicsModelError, spiderbot_mjcf  # noqa: E402
from spiderbot_rt.sim.physics.parity import ParityCheck  # noqa: E402
from spiderbot_rt.sim.worlds import create_world  # noqa: E402
from spiderbot_rt.timebase import SimClock  # noqa: E402

from conftest import CONFIG  # noqa: E402


def physics_config(**sim):
    c = load_config(CONFIG)
    return dataclasses.replace(c, sim=dataclasses.replace(c.sim, world="physics", **sim))


@pytest.fixture
def make_rt():
    built = []

    def make(vx=0.0, vy=0.0, wz=0.0, config=None):
        cfg = config or physics_config()
        clock = SimClock()
        world = create_world(cfg, clock)
        rt = runtime.build(cfg, clock=clock, world=world,
                           commands=FixedCommand(Command(vx=vx, vy=vy, wz=wz, source="test")))
        built.append((rt, world))
        rt.loop.start()
        return rt, world

    yield make
    for rt, world in built:
        rt.close()
        world.close()


RUNNING, FAULT = State.RUNNING.value, State.FAULT.value


def run_for(rt, seconds, each=None):
    """Ticks for ``seconds`` on the simulated clock through the loop's public API (``each(record)`` after
    every tick); returns the last tick's record."""
    last = []

    def on_tick(record):
        last[:] = [record]
        if each:
            each(record)

    rt.loop.run_for(seconds, on_tick)
    return last[0] if last else None


def yaw_of(quat):
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def torque_registers(world):
    return [s.get("torque_enable") for s in world.servos.values()]


def test_geometry_fk_matches_the_generated_mjcf():
    """robot/geometry.py's kinematics (the URDF's, the demo gait's) and the rebuilt training model, bound
    through the built-in map (the project's joints -> the authors'), put every foot at the same place."""
    from spiderbot_rt.sim.physics import hexapod as H
    from spiderbot_rt.sim.physics.world import _close_linkages
    cfg = physics_config()
    world = create_world(cfg, SimClock(), register=False)
    try:
        m, d, b = world.model, world.data, world.binding
        assert b.mj_joints[:2] == ["calf_motor_link_joint_leg_5", "parallel_link_top_joint_leg_5"]
        rng = np.random.default_rng(3)
        for leg in G.LEGS:
            coxa, femur = rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.5)
            q = world.joint_positions()
            q[list(cfg.joints).index(f"{leg}_coxa")] = coxa
            q[list(cfg.joints).index(f"{leg}_femur")] = femur
            d.qpos[b.qpos_adr] = b.to_mj(q)
            _close_linkages(mujoco, m, d, b)
            pos, quat = world.base_pose()
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, quat)
            foot = d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"foot_{H.PROJECT_LEG[leg]}")]
            # the 4-bar is nearly a parallelogram in the training model (L2 0.4 mm shorter than L1): mm
            np.testing.assert_allclose(rot.reshape(3, 3).T @ (foot - pos),
                                       G.leg_frames(leg, coxa, femur)["foot"][:3, 3], atol=0.006)
        assert sum(m.body_mass) == pytest.approx(G.robot_mass()) == pytest.approx(3.082)
    finally:
        world.close()


def test_neutral_stance_angle_clearance_and_standing_power(make_rt):
    """The paper's neutral stance on the training model, standing on the simulated clock: L1 at most 10 deg
    above the horizontal and the base at least 10 cm above the ground; every foot down; the femur torque
    what the rebuilt model needs."""
    rt, world = make_rt()
    assert run_for(rt, rt.config.safety.standup_s + 3.0).state == RUNNING
    assert torque_registers(world) == [1] * 12
    q = world.joint_positions()
    femurs = [i for i, n in enumerate(rt.config.joints) if n.endswith("femur")]
    l1_deg = np.degrees(q[femurs])          # the project's femur angle is L1's angle above the horizontal
    assert 0.0 < l1_deg.max() <= 10.0
    pos, _ = world.base_pose()
    assert pos[2] >= 0.100                  # clearance: the base origin (the hips' plane) above the ground
    assert pos[2] == pytest.approx(G.stance_height(q[femurs].mean()), abs=0.004)
    gt = world.ground_truth()
    assert all(gt.foot_contact) and len(gt.foot_contact) == 6
    assert world.tilt_deg() < 1.0


def _standing(spring: bool, payload_kg: float, seconds: float = 1.0):
    cfg = physics_config(spring=spring, payload_kg=payload_kg)
    clock = SimClock()
    world = create_world(cfg, clock)
    rt = runtime.build(cfg, clock=clock, world=world, commands=FixedCommand(Command(source="test")))
    try:
        rt.loop.start()
        assert run_for(rt, cfg.safety.standup_s + 1.0).state == RUNNING
        g0 = world.ground_truth()
        run_for(rt, seconds)
        g1 = world.ground_truth()
        femurs = [i for i, n in enumerate(cfg.joints) if n.endswith("femur")]
        t = (g1.t_ns - g0.t_ns) / 1e9
        return {"femur_nm": float(np.mean(np.abs(g1.joint_torque[femurs]))),
                "electrical_w": (g1.electrical_j - g0.electrical_j) / t,
                "height": float(g1.base_pos[2]), "femur": float(np.mean(g1.joint_pos[femurs]))}
    finally:
        rt.close()
        world.close()


def test_payload_static_femur_torque_and_the_spring():
    """The paper: 'payload up to 3.25 kg with no additional [static] torque' (tolerance here: 0.05 N m per
    femur, a 10th of the standing torque). The training model does NOT reproduce it: its tendon spring
    (1000 N/m, rest 0.12 m between L1 and L3) barely changes with the load, so the femurs carry the whole
    payload, m g / 6 x L1 cos(L1 angle) each; the spring offsets a fixed part of the stance torque
    (here measured: sprung vs unsprung at 0 kg). Pinned so a change to the mechanism shows."""
    s0, s3 = _standing(True, 0.0), _standing(True, 3.25)
    u0 = _standing(False, 0.0)
    extra = s3["femur_nm"] - s0["femur_nm"]
    rigid = 3.25 * 9.81 / 6 * G.L1_MODEL * math.cos(s3["femur"])   # every newton of the payload on the femurs
    assert extra == pytest.approx(rigid, rel=0.2)
    assert extra > 0.05                                              # the paper's claim fails on this model
    assert 0.1 < (u0["femur_nm"] - s0["femur_nm"]) / u0["femur_nm"] < 0.3   # the spring carries ~17 % at 0 kg
    # sprung vs unsprung standing power (paper: over 90 % less). On this model's torques, with the electrical
    # model fitted to the paper's table (board-dominated), a few per cent: the claim fails here too
    reduction = 1 - s0["electrical_w"] / u0["electrical_w"]
    assert 0.0 < reduction < 0.2
    assert s3["height"] >= 0.09     # still standing, the servos give a little under 3.25 kg


def test_exported_mjcf_in_plain_mujoco_has_the_servos_limits(tmp_path):
    """`sim export-mjcf` writes a file plain MuJoCo loads: position servos (kp 10) with force ranges at the
    training effort limits (1.5 N m hip, 2.0 N m femur), joint limits, six 4-bar connect equalities and
    six spring tendons (none with --no-spring); the printed hash is the file's."""
    import hashlib

    from click.testing import CliRunner

    from spiderbot_rt.cli import main
    for flag, tendons in (("--spring", 6), ("--no-spring", 0)):
        out = tmp_path / f"m{tendons}.xml"
        r = CliRunner().invoke(main, ["sim", "export-mjcf", "--config", CONFIG, flag, "--terrain", "slope:10",
                                      "-o", str(out), "--urdf", str(tmp_path / "r.urdf")])
        assert r.exit_code == 0, r.output
        assert hashlib.sha256(out.read_bytes()).hexdigest() in r.output
        m = mujoco.MjModel.from_xml_path(str(out))
        assert m.nu == 12 and all(m.actuator_forcelimited)
        hips = [a for a in range(m.nu) if "calf_motor" in mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a)]
        femurs = [a for a in range(m.nu) if a not in hips]
        np.testing.assert_allclose(m.actuator_forcerange[hips], [[-1.5, 1.5]] * 6)
        np.testing.assert_allclose(m.actuator_forcerange[femurs], [[-2.0, 2.0]] * 6)
        assert all(m.actuator_gainprm[:, 0] == 10.0)
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "parallel_link_top_joint_leg_1")
        assert m.jnt_limited[j] and tuple(m.jnt_range[j]) == pytest.approx((-0.4, 0.625))
        assert sum(m.eq_type == mujoco.mjtEq.mjEQ_CONNECT) == 6 and m.ntendon == tendons
        if tendons:
            assert m.tendon_stiffness[0] == 1000.0 and m.tendon_lengthspring[0][0] == pytest.approx(0.12)
    assert "<robot" in (tmp_path / "r.urdf").read_text()
    r = CliRunner().invoke(main, ["sim", "export-mjcf", "--config", CONFIG, "--terrain", "cliff", "-o",
                                  str(tmp_path / "x.xml")])
    assert r.exit_code == 2 and "unknown terrain" in r.output and "Traceback" not in r.output


def test_pushes_the_tilt_fault_catches_and_one_it_does_not(make_rt):
    """`--inject 'Ts body push ...'`: a physical push (a force on the base 5 cm above its centre of mass).
    20 N for 0.1 s: the robot sways under a degree and keeps RUNNING. 150 N for 0.3 s from the side: it
    rolls over, the tilt fault trips (45 deg for 5 ticks) and every servo's own torque register is off."""
    from spiderbot_rt.sim import scenario
    rt, world = make_rt()
    assert run_for(rt, rt.config.safety.standup_s + 0.5).state == RUNNING
    scenario.apply(rt, scenario.parse(["0.2s body push 20N"], rt.config))
    worst = []
    last = run_for(rt, 1.5, lambda r: worst.append(world.tilt_deg()))
    assert last.state == RUNNING and 0.05 < max(worst) < 5.0
    scenario.apply(rt, scenario.parse(["0.2s body push 150N@90/0.3s"], rt.config))
    worst.clear()
    last = run_for(rt, 1.5, lambda r: worst.append(world.tilt_deg()))
    assert last.state == FAULT and any("tilt" in f for f in last.faults)
    assert max(worst) > 45
    assert torque_registers(world) == [0] * 12
    with pytest.raises(scenario.ScenarioError, match="push"):
        scenario.parse(["1s body push 20kg"], rt.config)


def test_walk_forward_and_sim2sim_parity(make_rt):
    """vx = 0.3 for 10 s: >= 1 m forward, upright; over a 20 s walk the observation built through bytes
    and registers matches the one computed from the physics state within the quantisation bounds."""
    rt, world = make_rt(vx=0.3)
    run_for(rt, rt.config.safety.standup_s + 0.5)
    parity = ParityCheck(world, rt.policy.contract, rt.config)
    tilt = []
    volts = []

    def each(record):
        volts.append(world.servos["FL_femur"].get("present_voltage"))
        parity.feed(record)
        tilt.append(rt.ground_truth.snapshot(record).base_quat)   # the runtime's tap (what the log gets)

    p0, q0 = world.base_pose()
    run_for(rt, 10.0, each)
    p1, _ = world.base_pose()
    last = run_for(rt, 10.0, each)
    c, s = math.cos(yaw_of(q0)), math.sin(yaw_of(q0))
    forward = c * (p1 - p0)[0] + s * (p1 - p0)[1]
    assert forward >= 1.0
    assert last.state == RUNNING and torque_registers(world) == [1] * 12
    up = [1 - 2 * (q[1] ** 2 + q[2] ** 2) for q in tilt]   # z of the body's up axis in the world
    assert min(up) > math.cos(math.radians(20))
    assert parity.count >= 990
    assert parity.violations() == []
    # the battery sags with the servos' current: the servos' own voltage registers see it
    assert min(volts) <= max(volts) - 3 and world.battery_current_a > 1.0
    rep = parity.report()
    assert rep["joint_pos"]["max"] > 0   # quantisation is visible: the check compares real bytes


def test_turn_in_place(make_rt):
    rt, world = make_rt(wz=0.4)
    run_for(rt, rt.config.safety.standup_s + 0.5)
    turned = 0.0
    last = [yaw_of(world.base_pose()[1])]

    def each(record):
        y = yaw_of(world.base_pose()[1])
        nonlocal turned
        turned += (y - last[0] + math.pi) % (2 * math.pi) - math.pi
        last[0] = y

    assert run_for(rt, 10.0, each).state == RUNNING
    assert math.degrees(turned) >= 45


def test_push_over_trips_the_tilt_fault_and_the_servos_unload(make_rt):
    rt, world = make_rt()
    assert run_for(rt, rt.config.safety.standup_s + 1.0).state == RUNNING
    assert torque_registers(world) == [1] * 12
    world.at(rt.clock.now_ns() / 1e9 + 0.1, lambda w: w.push((0, 0, 0), 0.3, torque_nm=(25, 0, 0)))
    last = run_for(rt, 1.5)
    assert last.state == FAULT
    assert any("tilt" in f for f in last.faults)
    assert torque_registers(world) == [0] * 12          # the firmware's own torque_enable registers
    assert all(world.servos[n].motor_torque() == 0.0 for n in world.servos)


def test_user_mjcf_through_a_joint_map(tmp_path, make_rt):
    """A user's MJCF with its own joint and site names plugs in by config ({joint, sign, offset} entries);
    the authors' own file (their joint names; here our rebuild with an STL visual whose file is missing)
    loads through the built-in map, the missing mesh skipped with a note."""
    from spiderbot_rt.sim.physics import hexapod as H
    xml = spiderbot_mjcf()
    jmap = {}
    for cfg_joint, (mj, sign, offset) in H.project_joint_map().items():
        new = f"user_{cfg_joint.lower()}"
        xml = xml.replace(f'"{mj}"', f'"{new}"')
        jmap[cfg_joint] = {"joint": new, "sign": int(sign), "offset": offset}
    xml = xml.replace('site name="imu"', 'site name="imu_link"').replace('site="imu"', 'site="imu_link"')
    path = tmp_path / "user.xml"
    path.write_text(xml)
    cfg = physics_config(physics_model=str(path), physics_joint_map=jmap, physics_imu_site="imu_link")
    rt, world = make_rt(config=cfg)
    assert not world.binding.builtin
    assert run_for(rt, rt.config.safety.standup_s + 1.0).state == RUNNING
    q = world.joint_positions()
    femurs = [i for i, n in enumerate(cfg.joints) if n.endswith("femur")]
    np.testing.assert_allclose(q[femurs], G.DEFAULT_FEMUR, atol=0.05)
    bad = physics_config(physics_model=str(path), physics_joint_map={}, physics_imu_site="imu_link")
    with pytest.raises(PhysicsModelError, match="no joint 'FL_coxa'"):
        create_world(bad, SimClock(), register=False)
    authors = spiderbot_mjcf().replace("<asset>", '<compiler meshdir="assets"/>\n  <asset>\n    '
                                       '<mesh name="base_link" file="base_link.STL"/>', 1)
    authors = authors.replace('<geom name="body"', '<geom type="mesh" mesh="base_link" contype="0" conaffinity="0"/>'
                              '\n      <geom name="body"', 1)
    (tmp_path / "authors.xml").write_text(authors)
    cfg2 = physics_config(physics_model=str(tmp_path / "authors.xml"))
    w2 = create_world(cfg2, SimClock(), register=False)
    try:
        assert w2.binding.mj_joints == [H.project_joint_map()[n][0] for n in cfg2.joints]
        assert any("mesh file(s) missing" in n for n in w2.binding.notes)
    finally:
        w2.close()


def test_ground_truth_in_the_log_of_a_physics_run(tmp_path):
    """The composition root taps a physics world: the MCAP log (read with the mcap package's reader and
    checked against Foxglove's definitions) has /sim/ground_truth every tick, marked simulation-only
    and equal to the physics state; world -> base_truth on /tf; the foot contacts on /sim/contacts."""
    from test_foxglove_log import check_log

    from spiderbot_rt.logs.recorder import Recorder
    cfg = physics_config()
    clock = SimClock()
    world = create_world(cfg, clock)
    rec = Recorder(cfg, str(tmp_path), clock_ns=clock.now_ns)
    rt = runtime.build(cfg, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3, source="test")),
                       recorder=rec)
    truth_at = {}
    try:
        rec.start(rt)
        rt.loop.start()
        last = run_for(rt, cfg.safety.standup_s + 0.5,
                       lambda r: truth_at.setdefault(r.tick, (world.base_pose()[0], world.foot_contacts())))
        assert last.state == RUNNING
    finally:
        path = rec.close()
        rt.close()
        world.close()
    msgs = check_log(path)
    gts = msgs["/sim/ground_truth"]
    assert len(gts) == len(msgs["/timing"]) == last.tick + 1
    for m, timing in zip(gts, msgs["/timing"]):
        assert m["simulation_only"] is True and m["timestamp"] == timing["timestamp"]
    tick = msgs["/timing"][-1]["tick"]
    pos, contacts = truth_at[tick]
    np.testing.assert_allclose(gts[-1]["base_position"], pos, atol=2e-6)
    assert gts[-1]["foot_contact"] == list(contacts) and len(contacts) == 6 and sum(contacts) >= 1
    assert len(gts[-1]["joint_power"]) == 12 and gts[-1]["joint_name"] == list(cfg.joints)
    truth_tf = [t for m in msgs["/tf"] for t in m["transforms"] if t["child_frame_id"] == "base_truth"]
    assert len(truth_tf) == (last.tick + 2) // 2 and truth_tf[-1]["parent_frame_id"] == "world"
    assert truth_tf[-1]["translation"]["z"] == pytest.approx(G.stance_height(G.DEFAULT_FEMUR), abs=0.02)
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        reader = make_reader(f)
        att = {a.name: a for a in reader.iter_attachments()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    import hashlib
    assert hashlib.sha256(att["physics.mjcf"].data).hexdigest() == meta["physics.mjcf"]["sha256"] == world.mjcf_sha256
    assert b"calf_motor_link_joint_leg_1" in att["physics.mjcf"].data
    feet = msgs["/sim/contacts"][-1]["entities"]
    assert [e["frame_id"] for e in feet] == [f"{leg}_foot" for leg in G.LEGS]
    swing = {leg for m in msgs["/sim/contacts"] for leg, e in zip(G.LEGS, m["entities"])
             if e["spheres"][0]["color"]["a"] < 0.5}
    assert swing   # walking: the markers show feet in the air


def test_cli_bad_physics_model_is_one_line(tmp_path):
    from click.testing import CliRunner

    from spiderbot_rt.cli import main
    text = open(CONFIG).read().replace("  # physics_model: my_robot.xml", "  physics_model: missing.xml")
    cfg = tmp_path / "spiderbot.yaml"
    cfg.write_text(text)
    for args in (["run", "--config", str(cfg), "--physics", "--duration", "1", "--no-log", "--no-teleop",
                  "--quiet"], ["run", "--physics", "--config", str(cfg), "--duration", "1", "--no-log",
                               "--no-teleop", "--quiet"], ["bench", "walk", "--config", str(cfg)]):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 2, r.output
        assert "sim.physics_model: " in r.output and "missing.xml: no such file" in r.output
        assert "Traceback" not in r.output


def test_bench_walk_reports_the_paper_table(config):
    from spiderbot_rt.bench import walk
    r = walk.run(config, seconds=0.5, settle_s=0.2, speeds=(0.2,))
    text = walk.report(r)
    assert "0.192" in text and "1.936" in text and "real-time factor" in text
    assert r["rows"][0]["speed"] > 0 and r["standing"]["power_w"] < 0.5
    assert r["rows"][0]["upright"] and r["clock"] == "sim" and len(r["mjcf_sha256"]) == 64


class _Horn:
    """A joint held at a given position/velocity (counts, counts/s): isolates the firmware's torque law."""

    def __init__(self, position, velocity=0.0):
        self.position, self.velocity = position, velocity
        self.torque, self.current_a = 0.0, 0.0

    def state(self):
        return self.position, self.velocity

    def sample(self):
        pass


def test_servo_torque_law_follows_its_registers():
    """Torque from the firmware's registers: torque_enable, torque_limit, goal_speed, supply voltage,
    the torque-speed line; the load register reports it."""
    from spiderbot_rt.feetech.tables import ST3215
    from spiderbot_rt.sim.servo import SimServo
    s = SimServo(ST3215, 1, position=2048)
    horn = _Horn(2048.0)
    s.drive = horn
    s.advance(1)
    stall = s.motor.stall_nm
    assert s.motor_torque() == 0.0                          # torque off
    s.set("torque_enable", 1)
    s._write_memory(42, (2548).to_bytes(2, "little"))       # goal 500 counts (0.77 rad) ahead
    s.physics.supply_voltage = 7.4
    assert s.motor_torque() == pytest.approx(stall)          # saturated at stall
    s._write_memory(48, (300).to_bytes(2, "little"))        # torque_limit 30 %
    assert s.motor_torque() == pytest.approx(0.3 * stall)
    s._write_memory(48, (1000).to_bytes(2, "little"))
    s.physics.supply_voltage = 6.0
    assert s.motor_torque() == pytest.approx(stall * 6.0 / 7.4)
    s.physics.supply_voltage = 7.4
    horn.velocity = 0.5 * s.motor.no_load_rad_s * ST3215.counts_per_rad   # half no-load speed, driving
    s.advance(2)
    assert s.motor_torque() == pytest.approx(0.5 * stall, rel=1e-6)      # the torque-speed line
    s._write_memory(46, (200).to_bytes(2, "little"))        # goal_speed 200 counts/s: already faster -> brake
    assert s.motor_torque() < 0
    horn.torque = s.motor_torque()                          # what the physics world applies
    s.refresh(10**9)
    assert s.get("present_load") == round(1000 * horn.torque / stall) < 0 and s.get("present_speed") == round(horn.velocity)
    assert s.get("present_position") == 2048


def test_parity_catches_a_zero_error_the_runtime_cannot_see():
    """The world is mounted per the true config; the runtime runs with a coxa zero 60 counts off (a bad
    calibration). Everything the runtime checks itself looks fine; the parity check does not."""
    true_cfg = physics_config()
    j = true_cfg.joints["FL_coxa"]
    bad_cfg = dataclasses.replace(true_cfg, joints={**true_cfg.joints,
                                                    "FL_coxa": dataclasses.replace(j, zero=j.zero + 60)})
    clock = SimClock()
    world = create_world(true_cfg, clock)
    rt = runtime.build(bad_cfg, clock=clock, world=world, commands=FixedCommand(Command(source="test")))
    try:
        rt.loop.start()
        assert run_for(rt, rt.config.safety.standup_s + 0.3).state == RUNNING
        parity = ParityCheck(world, rt.policy.contract, bad_cfg)
        run_for(rt, 0.2, parity.feed)
        v = parity.violations()
        assert len(v) == 1 and v[0].startswith("joint_pos")
        assert parity.report()["joint_pos"]["max"] == pytest.approx(60 / j.counts_per_rad, abs=0.01)
    finally:
        rt.close()
        world.close()


def test_load_register_saturates_at_full_scale_on_a_full_battery():
    from spiderbot_rt.feetech.tables import ST3215
    from spiderbot_rt.sim.servo import SimServo
    s = SimServo(ST3215, 1, position=2048)
    horn = _Horn(2048.0)
    s.drive = horn
    s.set("torque_enable", 1)
    s._write_memory(42, (3000).to_bytes(2, "little"))
    s.physics.supply_voltage = 8.4
    horn.torque = s.motor_torque()
    assert horn.torque > s.motor.stall_nm          # more than rated at 8.4 V
    s.refresh(10**9)
    assert s.get("present_load") == 1000


def test_scripted_fall_through_world_body_trips_the_tilt_fault(make_rt):
    """The kinematic world's script hook (``world.body.roll = pi``, what ``--inject 'fall'`` does) works
    on the physics world too: the base is turned over and the physics takes it from there."""
    rt, world = make_rt()
    run_for(rt, rt.config.safety.standup_s + 0.5)
    world.at(rt.clock.now_ns() / 1e9 + 0.1, lambda w: setattr(w.body, "roll", math.pi))
    last = run_for(rt, 1.5)
    assert abs(world.body.roll) > math.radians(150)
    assert last.state == FAULT and any("tilt" in f for f in last.faults)
    assert torque_registers(world) == [0] * 12


def test_jammed_servo_holds_its_joint(make_rt):
    rt, world = make_rt(vx=0.3)
    run_for(rt, rt.config.safety.standup_s + 0.5)
    servo = world.servos["ML_coxa"]
    i = list(rt.config.joints).index("ML_coxa")
    servo.faults.jammed = True          # main's servo fault (sim/servo.py InjectedFaults.jammed)
    run_for(rt, 0.02)
    q0 = world.joint_positions()[i]
    run_for(rt, 0.5)
    assert world.joint_positions()[i] == q0
    servo.faults.jammed = False
    run_for(rt, 0.5)
    assert world.joint_positions()[i] != q0


def test_the_config_chooses_the_world_and_run_physics_leaves_no_process_state(config):
    from click.testing import CliRunner

    from spiderbot_rt.cli import main
    from spiderbot_rt.sim.physics.world import PhysicsWorld
    from spiderbot_rt.sim.world import SimWorld
    from spiderbot_rt.sim.worlds import with_world
    assert type(create_world(config, SimClock(), register=False)) is SimWorld
    physics = create_world(physics_config(), SimClock(), register=False)
    assert isinstance(physics, PhysicsWorld)
    physics.close()
    with pytest.raises(ValueError, match="create_world"):   # never a physics config run kinematically
        SimWorld(physics_config(), SimClock(), register=False)
    assert isinstance(create_world(with_world(config, "physics"), SimClock(), register=False), PhysicsWorld)
    r = CliRunner().invoke(main, ["run", "--physics", "--clock", "sim", "--duration", "0.2", "--no-log",
                                  "--quiet", "--config", CONFIG])
    assert r.exit_code == 0, r.output
    # `run --physics` chose the world through its config, not for the rest of the process
    assert type(create_world(config, SimClock(), register=False)) is SimWorld


@pytest.mark.realtime   # the live process and its WebSocket client run on the wall clock
def test_live_view_of_a_physics_run_serves_the_ground_truth():
    """``run --sim --physics --live``'s wiring: an independent ws-protocol client (tests/foxglove_check.py)
    gets /sim/ground_truth (simulation-only), world -> base_truth on /tf and the contact markers."""
    import asyncio
    import json

    pytest.importorskip("foxglove")
    pytest.importorskip("websockets")
    from foxglove_check import WsClient, check_foxglove, validate

    from spiderbot_rt.live.server import LiveServer
    cfg = physics_config()
    clock = SimClock()
    world = create_world(cfg, clock)
    live = LiveServer("127.0.0.1", 0)
    live.listen()
    rt = runtime.build(cfg, clock=clock, world=world, commands=FixedCommand(Command(vx=0.3, source="test")),
                       observers=[live])
    topics = ["/sim/ground_truth", "/sim/contacts", "/tf"]

    def watched_then_run_for(seconds):
        """The loop learns of the subscription from the live process's status, read every 25 ticks;
        until then it sends only transitions (no extras: no ground truth). On the simulated clock the
        loop outruns a loaded machine's live process, so tick on slowly until the loop knows it is
        watched (an event, within a wall-clock deadline), then the measured ``seconds``."""
        import time
        deadline = time.monotonic() + 60
        while not live.subscribed and time.monotonic() < deadline:
            rt.loop.run_for(0.1)
            time.sleep(0.05)
        assert live.subscribed, "the loop never learnt of the subscription"
        rt.loop.run_for(seconds)

    async def session():
        async with WsClient(f"ws://127.0.0.1:{live.port}") as c:
            await c.wait_for_channels(topics)
            await c.subscribe(topics)
            ticking = asyncio.get_running_loop().run_in_executor(None, watched_then_run_for, 2.0)
            got = []
            while not ticking.done():
                got += await c.messages(0.2)
            await ticking
            # the live process may lag the loop (a loaded machine): wait for each topic, not a fixed time
            return got + await c.messages_until(
                lambda more: set(topics) <= {ch["topic"] for ch, _, _ in got + more}, 30.0)

    try:
        rt.loop.start()
        got = asyncio.run(session())
    finally:
        live.close()
        rt.close()
        world.close()
    by_topic = {}
    for ch, _, payload in got:
        msg = json.loads(payload)
        validate(msg, json.loads(ch["schema"]))
        if ch["schemaName"].startswith("foxglove."):
            check_foxglove(ch["schemaName"], msg)
        by_topic.setdefault(ch["topic"], []).append(msg)
    assert by_topic["/sim/ground_truth"][-1]["simulation_only"] is True
    truth_tf = [t for m in by_topic["/tf"] for t in m["transforms"] if t["child_frame_id"] == "base_truth"]
    assert truth_tf and truth_tf[-1]["parent_frame_id"] == "world"
    assert len(by_topic["/sim/contacts"][-1]["entities"]) == 6
