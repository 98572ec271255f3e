"""mjlab metadata in every format variant (1.0 .. 1.6, the PR #903 interim), and config verification."""

import dataclasses

import numpy as np
import pytest

from spiderbot_rt.control.contract import ContractError, parse_metadata, verify_against_config
from spiderbot_rt.control.observation import ObservationBuilder
from spiderbot_rt.robot.config import JOINT_NAMES, PassiveJoint

J = ",".join(JOINT_NAMES)
DEF = ",".join(["0.000", "0.200"] * 6)
BASE = {"run_path": "local", "joint_names": J, "joint_stiffness": ",".join(["10.000"] * 12),
        "joint_damping": ",".join(["0.500"] * 12), "default_joint_pos": DEF, "command_names": "twist",
        "observation_names": "base_ang_vel,projected_gravity,joint_pos,joint_vel,actions,command",
        "action_scale": "0.25"}
ACT = set(JOINT_NAMES)


def test_mjlab_1_0_eight_keys_scalar_scale():
    c = parse_metadata(BASE, 45, 12, ACT)
    assert c.variant == "mjlab 1.0-1.5.0" and c.obs_dim == 45
    assert np.all(c.action_scale == 0.25) and all(t.history == 1 for t in c.terms)


def test_action_scale_as_csv():
    meta = dict(BASE, action_scale=",".join(["0.300", "0.500"] * 6))
    c = parse_metadata(meta, 45, 12, ACT)
    assert c.action_scale[0] == 0.3 and c.action_scale[1] == 0.5


def test_mjlab_1_6_terms_with_sub_delimiter_history_and_clip():
    meta = dict(BASE,
                observation_terms_scale="0.250;0.250;0.500,1.000,1.000,0.050,1.000,1.000",
                observation_terms_flatten_history_dim="1.000,1.000,1.000,1.000,1.000,1.000",
                observation_terms_history_length="3.000,0.000,0.000,0.000,0.000,0.000",
                observation_terms_clip="-inf;inf,-inf;inf,-100.000;100.000,-inf;inf,-inf;inf,-inf;inf")
    c = parse_metadata(meta, 45 + 6, 12, ACT)
    ang = c.terms[0]
    assert ang.history == 3 and list(ang.scale) == [0.25, 0.25, 0.5]
    assert c.terms[2].clip == (-100.0, 100.0)
    assert c.terms[3].scale[0] == pytest.approx(0.05)


def test_pr903_interim_clip_key():
    meta = dict(BASE, observation_term_clip="[-inf, inf],[-inf, inf],[-1.0, 1.0],[-inf, inf],[-inf, inf],[-inf, inf]")
    c = parse_metadata(meta, 45, 12, ACT)
    assert "PR #903" in c.variant and c.terms[2].clip == (-1.0, 1.0)


def test_dimension_mismatch_says_what_differs():
    with pytest.raises(ContractError, match=r"add up to 45 floats .* but the graph input is 48"):
        parse_metadata(BASE, 48, 12, ACT)


def test_unknown_term_refused():
    meta = dict(BASE, observation_names=BASE["observation_names"] + ",height_scan")
    with pytest.raises(ContractError, match="'height_scan' is not supported"):
        parse_metadata(meta, 45, 12, ACT)


def test_missing_metadata_needs_explicit_contract():
    with pytest.raises(ContractError, match="policy.contract"):
        parse_metadata({"run_path": "local"}, 45, 12, ACT)


def test_base_lin_vel_refused_unless_substitute_chosen(config):
    meta = dict(BASE, observation_names="base_lin_vel," + BASE["observation_names"])
    c = parse_metadata(meta, 48, 12, ACT)
    with pytest.raises(ContractError, match="base_lin_vel"):
        verify_against_config(c, config)
    cfg = dataclasses.replace(config, policy=dataclasses.replace(config.policy, base_lin_vel_substitute="zero"))
    verify_against_config(c, cfg)


def test_joint_name_mismatch_named(config):
    meta = dict(BASE, joint_names=J.replace("RR_femur", "RR_thigh"))
    c = parse_metadata(meta, 45, 12, ACT | {"RR_thigh"})
    with pytest.raises(ContractError) as e:
        verify_against_config(c, config)
    assert "'RR_thigh'" in str(e.value) and "'RR_femur' is not in the policy" in str(e.value)


def test_passive_tibia_joints_filled_from_couplings(config):
    names = JOINT_NAMES + tuple(f"{leg}_tibia" for leg in ("FL", "ML", "RL", "FR", "MR", "RR"))
    meta = dict(BASE, joint_names=",".join(names), default_joint_pos=DEF + "," + ",".join(["-0.200"] * 6))
    c = parse_metadata(meta, 3 + 3 + 18 + 18 + 12 + 3, 12, ACT)
    passive = tuple(PassiveJoint(f"{leg}_tibia", {f"{leg}_femur": -1.0}) for leg in
                    ("FL", "ML", "RL", "FR", "MR", "RR"))
    cfg = dataclasses.replace(config, policy=dataclasses.replace(config.policy, passive_joints=passive))
    verify_against_config(c, cfg)
    b = ObservationBuilder(c, cfg)
    q = np.zeros(12)
    q[1] = 0.5  # FL_femur
    obs = b.build(np.zeros(3), np.array([0, 0, -1.0]), q, np.zeros(12), np.zeros(12), np.zeros(3))
    joint_pos = obs[6:24]
    assert joint_pos[1] == pytest.approx(0.5 - 0.2)
    assert joint_pos[12] == pytest.approx(-0.5 + 0.2)  # FL_tibia = -FL_femur, relative to -0.2


def test_history_is_term_major_oldest_first_and_backfilled(config):
    meta = dict(BASE, observation_terms_scale=",".join(["1.000"] * 6),
                observation_terms_history_length="2.000,0.000,0.000,0.000,0.000,0.000",
                observation_terms_clip=",".join(["-inf;inf"] * 6))
    c = parse_metadata(meta, 48, 12, ACT)
    b = ObservationBuilder(c, config)
    z = np.zeros(12)
    o1 = b.build(np.array([1.0, 2, 3]), np.array([0, 0, -1.0]), z, z, z, np.zeros(3)).copy()
    assert list(o1[:6]) == [1, 2, 3, 1, 2, 3]
    o2 = b.build(np.array([4.0, 5, 6]), np.array([0, 0, -1.0]), z, z, z, np.zeros(3))
    assert list(o2[:6]) == [1, 2, 3, 4, 5, 6]


def test_policy_inspect_cli(config):
    from click.testing import CliRunner
    from spiderbot_rt.cli import main
    from spiderbot_rt.runtime import resolve_policy_path
    from conftest import CONFIG
    r = CliRunner().invoke(main, ["policy", "inspect", resolve_policy_path(config), "--config", CONFIG])
    assert r.exit_code == 0, r.output
    assert "observation: 45 floats" in r.output and "matches the robot description" in r.output
