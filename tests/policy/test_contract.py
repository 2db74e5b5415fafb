"""Contract invariants that no export or load path may bend."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from policy.contract import DEFAULT_CONTRACT, PolicyContract

ARMS = DEFAULT_CONTRACT.joint_names[12:26]


def test_a_contract_with_a_stacked_history_is_refused_not_half_filled():
    with pytest.raises(ValueError, match="history"):
        dataclasses.replace(DEFAULT_CONTRACT, history=3)


def test_held_joints_get_the_default_pose_whatever_the_action_and_the_others_follow_it():
    held = DEFAULT_CONTRACT.with_held_joints(ARMS)
    action = np.linspace(-2.0, 2.0, 26)
    default = np.asarray(DEFAULT_CONTRACT.default_q)
    targets = held.targets(action)
    np.testing.assert_array_equal(targets[12:26], default[12:26])
    np.testing.assert_allclose(targets[:12], default[:12] + 0.25 * action[:12])
    np.testing.assert_allclose(DEFAULT_CONTRACT.targets(action), default + 0.25 * action)  # nothing held


def test_held_joints_travel_in_the_json_and_files_from_before_them_hold_nothing():
    held = DEFAULT_CONTRACT.with_held_joints(ARMS)
    again = PolicyContract.from_json(held.to_json())
    assert again == held and again.held_joints == ARMS
    assert DEFAULT_CONTRACT.differences(again) == []  # a policy's own field, like its gains
    older = json.loads(DEFAULT_CONTRACT.to_json())
    del older["held_joints"]
    assert PolicyContract.from_json(json.dumps(older)).held_joints == ()


@pytest.mark.parametrize("names", [("no_such_joint",), (ARMS[0], ARMS[0])])
def test_held_joints_must_be_distinct_policy_joints(names):
    with pytest.raises(ValueError, match="held_joints"):
        DEFAULT_CONTRACT.with_held_joints(names)
