"""The authors' published policy signatures through the whole runtime, on the simulated clock.

Policies with the exact layouts of ERC-BPGC/SpiderBot's (tools/make_paper_policies.py: random weights, the
mjlab 1.6 metadata keys where an export would carry them) run on the paper-hardware config
(config/spiderbot-paper.yaml) through the byte-level servos. Every observation is checked element by element
against one built here independently, from the paper's term list and the authors' deploy arithmetic (servo
IDs, MIDDLE_POS, counts per radian written out below, not read from the config), and every goal count on the
wire against ``hardware_deploy.py``'s ``scale_action_to_servo_ticks`` for the same raw action.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
from collections import deque

import numpy as np
import pytest

from spiderbot_rt import runtime
from spiderbot_rt.control.contract import ContractError
from spiderbot_rt.control.loop import Command, FixedCommand
from spiderbot_rt.control.safety import State
from spiderbot_rt.robot.config import load_config
from spiderbot_rt.sim.world import create_world
from spiderbot_rt.timebase import SimClock

from conftest import REPO

PAPER = os.path.join(REPO, "config", "spiderbot-paper.yaml")
_spec = importlib.util.spec_from_file_location("make_paper_policies", os.path.join(REPO, "tools", "make_paper_policies.py"))
mpp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mpp)

# --- hardware_deploy.py (ERC-BPGC/SpiderBot 2beb57e), written out: leg i (0..5) = the MJCF's leg i+1 ------
ID_SC = [6, 3, 1, 5, 2, 4]
ID_ST = [7, 8, 9, 10, 11, 12]
MIDDLE_SC = {1: 433, 2: 526, 3: 493, 4: 555, 5: 491, 6: 482}
MIDDLE_ST = {7: 1970, 8: 3059, 9: 2029, 10: 1846, 11: 2039, 12: 2056}
TICKS_SC, TICKS_ST = 300, 750
LIMIT_SC, LIMIT_ST = 175, 400

# --- the paper's actor term lists: (name, frames, scale, clip) ---------------------------------------------
# env_cfgs.py (2beb57e) under mjlab's default histories; sim2sim/history_obs.py; hardware_deploy.py
ROUGH = [("base_ang_vel", 1, 1.0, None), ("projected_gravity", 1, 1.0, None), ("joint_pos", 3, 1.0, 5.0),
         ("joint_vel", 3, 0.05, 5.0), ("actions", 3, 1.0, None), ("command", 1, 1.0, None)]
SIM2SIM = [(n, 3 if n != "command" else 1, s, c) for n, _, s, c in ROUGH]
SINGLE = [(n, 1, s, None) for n, _, s, _ in ROUGH]
IMU_FREE_27 = [("joint_pos", 1, 1.0, None), ("actions", 1, 1.0, None), ("command", 1, 1.0, None)]
IMU_FREE_39 = [("joint_pos", 1, 1.0, None), ("joint_vel", 1, 1.0, None), ("actions", 1, 1.0, None),
               ("command", 1, 1.0, None)]
# sim2sim processing (test.py): raw clip 3, scale 0.25, processed clip; the deploy: scale 0.5, clip +-1
HIP_TRAIN, FEMUR_TRAIN = (-0.75, 0.75), (-0.4, 0.625)     # env_cfgs.py JointPositionActionCfg.clip
HIP_SIM, FEMUR_SIM = (-0.65, 0.65), (-0.35, 0.55)         # sim2sim/test.py PROCESSED_ACTION_CLIP


def rough_processing(hip, femur):
    def f(raw):
        a = np.clip(np.asarray(raw, np.float64), -3.0, 3.0)
        t = a * 0.25
        lo = np.array([hip[0], femur[0]] * 6)
        hi = np.array([hip[1], femur[1]] * 6)
        return a, np.clip(t, lo, hi)       # (what `actions` observes, the joint delta)
    return f


def deploy_processing(raw):
    t = np.clip(np.asarray(raw, np.float64) * 0.5, -1.0, 1.0)   # action = clip(action * ACTION_SCALE, -1, 1)
    return t, t                                                  # last_action = that processed action


VARIANTS = {
    # file: (term list, rate Hz, processing, command ranges x, y, yaw)
    "rough_mjlab": (ROUGH, 40, rough_processing(HIP_TRAIN, FEMUR_TRAIN), (0.5, 0.5, 0.7)),
    "rough_sim2sim_mjlab": (SIM2SIM, 40, rough_processing(HIP_SIM, FEMUR_SIM), (0.5, 0.5, 0.7)),
    "rough_nometa": (ROUGH, 40, rough_processing(HIP_TRAIN, FEMUR_TRAIN), (0.5, 0.5, 0.7)),
    "single_frame": (SINGLE, 40, rough_processing(HIP_SIM, FEMUR_SIM), (0.5, 0.5, 0.7)),
    "imu_free_27": (IMU_FREE_27, 50, deploy_processing, (0.5, 0.5, 1.0)),
    "imu_free_39": (IMU_FREE_39, 50, deploy_processing, (0.5, 0.5, 1.0)),
}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return mpp.write_all(str(tmp_path_factory.mktemp("paper_policies")), gain=1.5)


def paper_config(rate_hz=40, **safety):
    c = runtime.simulated_counterpart(load_config(PAPER))
    # the deploy has no step limit, tracking, jam or |action| checks: off here, so the arithmetic is all that acts
    s = dict(max_step_rad=10.0, max_tracking_error_rad=10.0, stuck_sweep_rad=100.0, standup_s=1.0,
             max_abs_action=1000.0)
    s.update(safety)
    return dataclasses.replace(c, control=dataclasses.replace(c.control, rate_hz=float(rate_hz)),
                               safety=dataclasses.replace(c.safety, **s))


def leg_order(config):
    """Config joint indices in the policy's order (leg 1 hip, leg 1 femur, ...), found by servo ID."""
    names = list(config.joints)
    by_id = {(j.model.name, j.id): i for i, j in enumerate(config.joints.values())}
    out = []
    for k in range(6):
        out += [by_id[("sc15", ID_SC[k])], by_id[("st3215", ID_ST[k])]]
    assert len(set(out)) == 12 == len(names)
    return out


def deploy_joint_pos(counts, order):
    """servo_ticks_to_radians: (ticks - MIDDLE_POS) / RADIANS_TO_TICKS, interleaved per leg."""
    out = []
    for k in range(6):
        out.append((counts[order[2 * k]] - MIDDLE_SC[ID_SC[k]]) / TICKS_SC)
        out.append((counts[order[2 * k + 1]] - MIDDLE_ST[ID_ST[k]]) / TICKS_ST)
    return np.array(out)


def deploy_ticks(delta):
    """scale_action_to_servo_ticks + publish's rounding: {servo ID: goal ticks}."""
    out = {}
    for k in range(6):
        sid, tid = ID_SC[k], ID_ST[k]
        out[sid] = np.round(np.clip(MIDDLE_SC[sid] + delta[2 * k] * TICKS_SC,
                                    MIDDLE_SC[sid] - LIMIT_SC, MIDDLE_SC[sid] + LIMIT_SC))
        out[tid] = np.round(np.clip(MIDDLE_ST[tid] + delta[2 * k + 1] * TICKS_ST,
                                    MIDDLE_ST[tid] - LIMIT_ST, MIDDLE_ST[tid] + LIMIT_ST))
    return out


class Reference:
    """The observation from the term list alone: per term clip, scale, then frames oldest -> newest,
    terms one after the other; after a reset the first frame fills every slot (history_obs.py)."""

    def __init__(self, terms):
        self.terms = terms
        self.h = {}

    def reset(self):
        self.h = {}

    def build(self, values):
        parts = []
        for name, frames, scale, clip in self.terms:
            v = np.asarray(values[name], np.float64)
            if clip is not None:
                v = np.clip(v, -clip, clip)
            v = v * scale
            if name not in self.h:
                self.h[name] = deque([v.copy() for _ in range(frames)], maxlen=frames)
            else:
                self.h[name].append(v.copy())
            parts += list(self.h[name])
        return np.concatenate(parts)


def operator_to_policy(cmd, ranges):
    """The paper config's frame: forward -> +lin_vel_y, left -> -lin_vel_x, turn -> +ang_vel_z; clamped."""
    v = np.array([-cmd.vy, cmd.vx, cmd.wz])
    r = np.array(ranges)
    return np.clip(v, -r, r)


def run_variant(path, rate, command, policy_contract="paper", seconds=2.5, **safety):
    cfg = paper_config(rate, **safety)
    cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, contract=policy_contract))
    clock = SimClock()
    world = create_world(cfg, clock)
    rt = runtime.build(cfg, clock=clock, world=world, policy_path=path, commands=FixedCommand(command),
                       latch_file=os.path.join(os.environ["SPIDERBOT_STATE_DIR"], "latch.json"))
    records = []
    try:
        rt.loop.start()
        rt.loop.run_for(seconds, records.append)
        registers = {n: dict(goal_position=s.get("goal_position"), goal_speed=s.get("goal_speed"),
                             acceleration=s.get("acceleration") if s.model.name == "st3215" else 0)
                     for n, s in world.servos.items()}
    finally:
        rt.close()
        world.close()
    return cfg, rt, records, registers


@pytest.mark.parametrize("name", list(VARIANTS))
def test_observation_and_servo_counts_match_the_papers_construction(files, name):
    terms, rate, process, ranges = VARIANTS[name]
    command = Command(vx=0.3, vy=0.6, wz=-0.9, source="test")   # left 0.6 and turn 0.9 exceed the ranges
    cfg, rt, records, registers = run_variant(files[name], rate, command)
    order = leg_order(cfg)
    assert rt.loop.period_ns == int(round(1e9 / rate))
    running = [r for r in records if r.observation is not None]
    assert len(running) >= int(0.5 * rate), [r.state for r in records][-5:]   # half a second of walking at least
    assert all(r.state == State.RUNNING.value for r in running) and not rt.loop.faults
    ref = Reference(terms)
    prev_raw = None
    clipped = {"raw": 0, "target": 0, "ticks": 0}
    for r in records:
        if r.observation is None:
            prev_raw = None
            continue
        if prev_raw is None:
            ref.reset()
            seen = np.zeros(12)
        else:
            seen, _ = process(prev_raw)
        values = {"base_ang_vel": r.imu.gyro, "projected_gravity": r.imu.projected_gravity,
                  "joint_pos": deploy_joint_pos(r.joints.counts, order),
                  "joint_vel": np.asarray(r.joints.velocity)[order],
                  "actions": seen, "command": operator_to_policy(r.command, ranges)}
        want = ref.build(values)
        assert r.observation.shape == want.shape
        np.testing.assert_allclose(r.observation, want, rtol=0, atol=2e-6,
                                   err_msg=f"{name} tick {r.tick}")
        # the action this tick -> goal counts, by the deploy's arithmetic (plus this config's joint limits,
        # which lie inside the deploy's tick limits: the femur's lower one is the MJCF's -0.4)
        _, delta = process(r.action)
        ticks = deploy_ticks(delta)
        sent = {cfg.joints[n].id: int(c) for n, c in zip(cfg.joints, r.sent_counts)}
        for k in range(6):
            tid = ID_ST[k]
            ticks[tid] = max(ticks[tid], MIDDLE_ST[tid] + round(-0.4 * TICKS_ST))
        assert sent == {sid: int(t) for sid, t in ticks.items()}, f"{name} tick {r.tick}"
        clipped["raw"] += int(np.any(np.abs(r.action) > 3.0))
        clipped["target"] += int(np.any(np.abs(np.asarray(r.action) * (0.25 if rate == 40 else 0.5)) > 0.65))
        clipped["ticks"] += int(any(abs(sent[sid] - MIDDLE_SC[sid]) == LIMIT_SC for sid in ID_SC))
        prev_raw = r.action
    assert clipped["target"] and clipped["ticks"], clipped   # the clips were exercised, not just passed through
    # through the servos: the last goal counts are in their registers, with the deploy's speeds
    last = running[-1]
    for n, c in zip(cfg.joints, last.sent_counts):
        j = cfg.joints[n]
        reg = registers[n]
        assert reg["goal_position"] == int(c)
        assert reg["goal_speed"] == (3000 if j.model.name == "sc15" else 5000)
        assert reg["acceleration"] == (0 if j.model.name == "sc15" else 100)


def test_the_command_frame_and_ranges_are_the_policys_not_a_constant(files):
    """The same operator command reaches two policies differently: each its own frame and trained ranges."""
    cmd = Command(vx=0.4, vy=-0.2, wz=0.8, source="test")
    for name, want in (("rough_mjlab", [0.2, 0.4, 0.7]), ("imu_free_27", [0.2, 0.4, 0.8])):
        rate = VARIANTS[name][1]
        _, _, records, _ = run_variant(files[name], rate, cmd, seconds=1.6)
        vec = [r.command_vector for r in records if r.observation is not None][-1]
        np.testing.assert_allclose(vec, want, atol=1e-6)


def test_a_fixed_command_outside_the_trained_range_is_refused(files, tmp_path):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    cfg_path = tmp_path / "paper.yaml"
    text = open(PAPER).read().replace("calibration_file: spiderbot-paper-calibration.yaml",
                                      f"calibration_file: {tmp_path / 'cal.yaml'}")
    cfg_path.write_text(text)
    r = CliRunner().invoke(main, ["run", "--sim", "--config", str(cfg_path), "--no-teleop", "--no-log",
                                  "--duration", "1", "--wz", "0.71"])
    assert r.exit_code == 2, r.output
    assert "turn 0.71 rad/s is outside the policy's range [-0.7, 0.7]" in r.output


def test_a_declared_rate_other_than_the_loops_is_refused(files):
    with pytest.raises(ContractError, match=r"trained at 40 Hz .* control.rate_hz is 50: it would run 25 % too fast"):
        run_variant(files["rough_mjlab"], 50, Command(source="test"), seconds=0.1)
    with pytest.raises(ContractError, match=r"trained at 50 Hz .* control.rate_hz is 40"):
        run_variant(files["imu_free_39"], 40, Command(source="test"), seconds=0.1)


def test_policy_inspect_explains_a_mismatch_in_one_line(files, tmp_path):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    text = open(PAPER).read().replace("calibration_file: spiderbot-paper-calibration.yaml",
                                      f"calibration_file: {tmp_path / 'cal.yaml'}")

    def inspect(path, contract=None):
        t = text if contract is None else text.replace("  contract: paper ", f"  contract: {contract} ")
        p = tmp_path / "c.yaml"
        p.write_text(t)
        return CliRunner().invoke(main, ["policy", "inspect", path, "--config", str(p)])

    ok = inspect(files["rough_mjlab"])
    assert ok.exit_code == 0, ok.output
    assert "control rate: 40 Hz" in ok.output and "observation: 117 floats" in ok.output
    assert "RL_coxa (calf_motor_link_joint_leg_1)" in ok.output and "forward -> +lin_vel_y" in ok.output
    r = inspect(files["rough_nometa"], "paper-rough-sim2sim")
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "graph input is 117; base_ang_vel and projected_gravity with 1 frame" in r.output
    r = inspect(files["rough_sim2sim_mjlab"], "paper-rough")
    assert r.exit_code == 2 and "disagree at term 0: metadata base_ang_vel x3, contract base_ang_vel x1" in r.output
    r = inspect(files["imu_free_39"], "paper-imu-free-27")
    assert r.exit_code == 2 and "(shipped contract of that size: paper-imu-free-39)" in r.output
    # the authors' names without a joint map
    r = CliRunner().invoke(main, ["policy", "inspect", files["rough_mjlab"]])
    assert r.exit_code == 2 and "0 of its joints are configured servos" in r.output and "policy.joint_map" in r.output


def test_the_paper_config_passes_doctor_and_calibrate_verify(tmp_path):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    p = tmp_path / "paper.yaml"
    p.write_text(open(PAPER).read().replace("calibration_file: spiderbot-paper-calibration.yaml",
                                            f"calibration_file: {tmp_path / 'cal.yaml'}")
                 .replace("dir: ../logs", f"dir: {tmp_path / 'logs'}"))
    r = CliRunner().invoke(main, ["doctor", "--sim", "--config", str(p)])
    assert r.exit_code == 0, r.output
    assert not [ln for ln in r.output.splitlines() if ln.startswith("FAIL")] and "paper_hold.onnx: 117 -> 12" in r.output
    r = CliRunner().invoke(main, ["calibrate", "verify", "--sim", "--config", str(p)])
    assert r.exit_code == 0 and "servos match the files" in r.output, r.output


def test_a_paper_signature_policy_walks_the_physics_model_through_the_servos(tmp_path):
    """The MuJoCo world (the packaged model until the rebuilt one lands) behind the byte-level servos, the
    paper config at 40 Hz, a 117-input policy with mjlab 1.6 metadata and the authors' joint names."""
    pytest.importorskip("mujoco")
    import onnx
    path = str(tmp_path / "rough_small.onnx")
    onnx.save(mpp.mlp(117, gain=0.05, seed=7, metadata=mpp.mjlab_metadata([0, 0, 3, 3, 3, 0], "small")), path)
    cfg = runtime.simulated_counterpart(load_config(PAPER))
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, world="physics"))
    clock = SimClock()
    world = create_world(cfg, clock)
    rt = runtime.build(cfg, clock=clock, world=world, policy_path=path,
                       commands=FixedCommand(Command(vx=0.2, source="test")),
                       latch_file=str(tmp_path / "latch.json"))
    records = []
    try:
        rt.loop.start()
        rt.loop.run_for(6.0, records.append)
        goal = {n: s.get("goal_position") for n, s in world.servos.items()}
        torque = [s.get("torque_enable") for s in world.servos.values()]
    finally:
        rt.close()
        world.close()
    running = [r for r in records if r.observation is not None]
    assert not rt.loop.faults and len(running) >= 2 * 40   # two seconds and more of RUNNING at 40 Hz
    assert rt.loop.period_ns == 25_000_000 and all(r.observation.shape == (117,) for r in running)
    assert all(np.allclose(r.command_vector, [0.0, 0.2, 0.0]) for r in running[5:])   # forward -> lin_vel_y
    last = running[-1]
    assert goal == {n: int(c) for n, c in zip(cfg.joints, last.sent_counts)} and all(torque)
    # the servos moved the joints of the MuJoCo model: the observed joint_pos history follows the counts
    assert max(float(np.max(np.abs(r.observation[6 + 24:6 + 36]))) for r in running) > 1e-3


def test_standup_keeps_its_speed_limit_then_the_buses_running_speeds(files):
    """goal_speed during the standup: the standup limit (1 rad/s: 300 and 750 counts/s here), never above a
    bus's running speed; once standing: the bus's goal_speed (SC 3000, ST 5000) and the ST acceleration 100."""
    cfg = paper_config(40, standup_s=1.0)
    clock = SimClock()
    world = create_world(cfg, clock)
    rt = runtime.build(cfg, clock=clock, world=world, policy_path=files["rough_mjlab"],
                       commands=FixedCommand(Command(source="test")),
                       latch_file=os.path.join(os.environ["SPIDERBOT_STATE_DIR"], "latch.json"))
    seen = {}

    def on_tick(r):
        seen.setdefault(r.state, {n: (s.get("goal_speed"), s.get("acceleration") if s.model.name == "st3215" else 0)
                                  for n, s in world.servos.items()})
    try:
        rt.loop.start()
        rt.loop.run_for(2.0, on_tick)
    finally:
        rt.close()
        world.close()
    for n, j in cfg.joints.items():
        sc = j.model.name == "sc15"
        assert seen["STANDUP"][n] == ((300, 0) if sc else (750, 100)), n
        assert seen["RUNNING"][n] == ((3000, 0) if sc else (5000, 100)), n


def test_policy_keys_in_the_config_are_checked_one_line_each(tmp_path):
    from spiderbot_rt.yamlsrc import ConfigError
    base = open(PAPER).read()
    cases = [("    calf_motor_link_joint_leg_1: RL_coxa", "    calf_motor_link_joint_leg_1: RL_hip", "no configured joint 'RL_hip'"),
             ("    calf_motor_link_joint_leg_2: RR_coxa", "    calf_motor_link_joint_leg_2: RL_coxa", "already mapped"),
             ("{forward: +lin_vel_y, left: -lin_vel_x, turn: +ang_vel_z}", "{forward: +lin_vel_y, left: -lin_vel_y, turn: +ang_vel_z}",
              "each to a different policy axis"),
             ("  contract: paper ", "  command_ranges: {ang_vel_z: [1, -1]}\n  contract: paper ", "command_ranges"),
             ("  st: {port: /dev/ttyACM1, baud: 1000000, goal_speed: 5000, acceleration: 100}",
              "  st: {port: /dev/ttyACM1, baud: 1000000, goal_speed: 5000, acceleration: 300}", "acceleration: must be 0..254")]
    for old, new, msg in cases:
        assert old in base, old
        with pytest.raises(ConfigError, match=msg):
            load_config(str(tmp_path / "c.yaml"), base.replace(old, new))


def test_contract_files_state_their_sizes_and_the_family_picks_by_size(files):
    from spiderbot_rt.control.contract import _spec_size, choose_contract, family
    sizes = {n: _spec_size(s, 12) for n, s in family("paper")}
    assert sizes == {"paper-imu-free-27": 27, "paper-imu-free-39": 39, "paper-rough": 117,
                     "paper-rough-1frame": 45, "paper-rough-sim2sim": 129}
    for n, size in sizes.items():
        assert choose_contract("paper", size, 12)[0] == n
    with pytest.raises(ContractError, match="matches none of the paper's layouts"):
        choose_contract("paper", 118, 12)


def test_config_rate_and_ranges_override_the_contracts(files):
    cfg = paper_config(50)
    cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, rate_hz=50.0,
                                                              command_ranges={"ang_vel_z": [-0.3, 0.3]}))
    p = runtime.load_policy(cfg, files["rough_mjlab"])
    assert p.contract.rate_hz == 50 and p.contract.rate_source == "config policy.rate_hz"
    assert p.contract.command_map.apply(0.0, 0.0, 0.9).tolist() == pytest.approx([0.0, 0.0, 0.3])
    assert "config policy.command_ranges" in p.contract.command_map.describe()


def test_control_dt_and_command_ranges_in_the_metadata_declare_rate_and_ranges():
    from spiderbot_rt.control.contract import parse_metadata
    meta = dict(mpp.mjlab_metadata([0, 0, 3, 3, 3, 0]), control_dt="0.025",
                command_ranges="-0.400;0.400,-0.300;0.300,-0.600;0.600")
    c = parse_metadata(meta, 117, 12, set(mpp.ACTUATED))
    assert c.rate_hz == 40 and c.rate_source == "metadata control_dt"
    assert c.command_map.apply(1.0, -1.0, 1.0).tolist() == pytest.approx([0.4, -0.3, 0.6])
    assert len(c.joint_names) == 12 and len(c.unobserved_joints) == 12   # the linkage's passive hinges
    undeclared = parse_metadata(mpp.mjlab_metadata([0, 0, 3, 3, 3, 0]), 117, 12, set(mpp.ACTUATED))
    assert undeclared.rate_hz is None and "mjlab velocity task defaults" in undeclared.command_map.describe()
