"""Export -> load round trip, and every kind of contract mismatch refuses to load with a reason."""
from __future__ import annotations

import dataclasses
import json
import zipfile

import numpy as np
import pytest
import torch

from policy.contract import DEFAULT_CONTRACT, PolicyContract, Term, assemble, pose_command
from policy.export import ContractError, export_policy, load_policy
from policy.networks import StudentNet


@pytest.fixture
def exported(tmp_path):
    torch.manual_seed(0)
    return export_policy(StudentNet(), tmp_path / "student.pt", provenance={"what": "random-weight test fixture"})


def test_round_trip_reruns_golden_pairs(exported):
    pol = load_policy(exported)
    assert pol.contract == DEFAULT_CONTRACT
    assert pol.provenance["what"] == "random-weight test fixture"
    c = DEFAULT_CONTRACT
    a = pol(torch.zeros(1, c.proprio_size), torch.zeros(1, *c.height_scan_shape), torch.zeros(1, *c.depth_shape))
    assert a.shape == (1, 26)


def test_contract_json_round_trip():
    assert PolicyContract.from_json(DEFAULT_CONTRACT.to_json()) == DEFAULT_CONTRACT


def test_wrong_joint_order_refuses(tmp_path):
    names = list(DEFAULT_CONTRACT.joint_names)
    names[0], names[6] = names[6], names[0]
    bad = dataclasses.replace(DEFAULT_CONTRACT, joint_names=tuple(names))
    path = export_policy(StudentNet(bad), tmp_path / "p.pt", bad)
    with pytest.raises(ContractError) as e:
        load_policy(path)
    assert any("joint order differs at 0: leg_r1_joint != leg_l1_joint" in p for p in e.value.problems)


def test_wrong_observation_shape_refuses(tmp_path):
    terms = (*DEFAULT_CONTRACT.proprio[:-1], Term("gait_clock", 3, 1.0, 1.0))
    bad = dataclasses.replace(DEFAULT_CONTRACT, proprio=terms)
    path = export_policy(StudentNet(bad), tmp_path / "p.pt", bad)
    with pytest.raises(ContractError) as e:
        load_policy(path)
    assert any(p.startswith("contract proprio") for p in e.value.problems)


def test_tampered_golden_pair_refuses(exported, tmp_path):
    # rewrite golden.json inside the TorchScript zip with one action changed
    src = zipfile.ZipFile(exported)
    out_path = tmp_path / "tampered.pt"
    with zipfile.ZipFile(out_path, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename.endswith("extra/golden.json"):
                golden = json.loads(data)
                golden[0]["action"][0] += 0.01
                data = json.dumps(golden).encode()
            dst.writestr(item, data)
    with pytest.raises(ContractError) as e:
        load_policy(out_path)
    assert any("golden pair 0: max action error" in p for p in e.value.problems)


def test_truncated_or_missing_file_refuses(exported, tmp_path):
    data = exported.read_bytes()
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ContractError, match="not a loadable TorchScript"):
        load_policy(trunc)
    with pytest.raises(ContractError, match="no such policy file"):
        load_policy(tmp_path / "absent.pt")


def test_assemble_layout_scales_and_clips():
    c = DEFAULT_CONTRACT
    b = 2
    q = np.tile(np.asarray(c.default_q), (b, 1))
    q[1, 3] += 0.2
    obs = assemble(c, pose_cmd=pose_command(np.zeros((b, 2)), np.zeros(b), np.array([[3.0, 1.0]] * b), np.full(b, 4.0)),
                   base_ang_vel=np.array([[0.0, 0.0, 100.0]] * b), projected_gravity=np.array([[0, 0, -1.0]] * b),
                   joint_pos=q, joint_vel=np.zeros((b, 26)), last_action=np.zeros((b, 26)), time_left=np.array([5.0, 1.0]),
                   walk_steps=np.array([0, 50]), height_scan=np.full((b, 187), 1.8), depth=np.zeros((b, 18, 32)))
    p = obs["proprio"]
    assert p.shape == (b, c.proprio_size) and p.dtype == np.float32
    np.testing.assert_allclose(p[0, :3], [3.0, 1.0, 4.0 - 2 * np.pi], atol=1e-6)  # heading wrapped to (-pi, pi]
    assert p[0, 5] == 10.0  # ang vel 100 * 0.25 clipped at 10
    assert p[1, 9 + 3] == pytest.approx(0.2) and p[0, 9 + 3] == 0.0
    assert p[0, -3] == pytest.approx(0.5)
    # the gait clock: phase 0 at WALK's first tick; 50 ticks (1 s) into a 0.8 s cycle is phase 0.25
    np.testing.assert_allclose(p[:, -2:], [[0.0, 1.0], [1.0, 0.0]], atol=1e-6)
    assert obs["height_scan"].shape == (b, 1, 17, 11) and obs["depth"].shape == (b, 1, 18, 32)


def test_trained_gains_travel_with_the_policy_within_the_robot_range(tmp_path):
    from drivers.robot import ROBOT

    blended = DEFAULT_CONTRACT.with_gains(0.5 * (ROBOT.kp + ROBOT.hold_kp), 0.5 * (ROBOT.kd + ROBOT.hold_kd))
    pol = load_policy(export_policy(StudentNet(blended), tmp_path / "ok.pt", blended))
    assert np.allclose(pol.contract.kp, 0.5 * (ROBOT.kp + ROBOT.hold_kp)[:26])
    too_stiff = DEFAULT_CONTRACT.with_gains(ROBOT.hold_kp * 1.5, ROBOT.kd)
    with pytest.raises(ContractError) as e:
        load_policy(export_policy(StudentNet(too_stiff), tmp_path / "bad.pt", too_stiff))
    assert any("kp outside the robot's [policy, hold] gain range at leg_l1_joint" in p for p in e.value.problems)


def test_the_shipped_student_passes_the_contract_check():
    """The runtime's default policy loads through the contract check and is what its provenance says."""
    from runtime.arguments import DEFAULT_POLICY

    pol = load_policy(DEFAULT_POLICY)
    c = pol.contract
    assert c.version == DEFAULT_CONTRACT.version and c.proprio == DEFAULT_CONTRACT.proprio
    beside = json.loads((DEFAULT_POLICY.parent / "provenance.json").read_text())
    assert pol.provenance["stage1_rounds"] == beside["stage1_rounds"] and "simulation only" in beside["status"]
    assert c.held_joints == c.joint_names[12:26]  # its teacher held the arms: the robot gets their default pose
    a = pol(torch.zeros(4, c.proprio_size), torch.zeros(4, *c.height_scan_shape), torch.zeros(4, *c.depth_shape))
    assert a.shape == (4, 26) and torch.isfinite(a).all() and a.abs().max() > 0  # trained weights, not zeros
