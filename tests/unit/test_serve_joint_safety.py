"""Joint-range and joint-velocity checks on joint-target chunks (lap/serve/safety.py), with values checkable by
hand: clip mode clips into the range and rate-limits from the previous clipped target, reject mode names the
action and the joint."""

from __future__ import annotations

import numpy as np
import pytest

from lap.config import SafetyConfig
from lap.serve.ik import JointLimits
from lap.serve.protocol import UnsafeActionError
from lap.serve.safety import apply_joint_safety

LIMITS = JointLimits(
    names=("pan", "lift"), lower=np.array([-1.0, -0.5]), upper=np.array([1.0, 0.5]), max_step=np.array([0.1, 0.2])
)
Q0 = np.array([0.0, 0.0])
CLIP, REJECT = SafetyConfig(mode="clip"), SafetyConfig(mode="reject")


def test_targets_within_limits_pass_unchanged():
    q = np.array([[0.1, 0.2], [0.2, 0.4], [0.25, 0.5]])
    for cfg in (CLIP, REJECT):
        safe, report = apply_joint_safety(q, Q0, LIMITS, cfg)
        np.testing.assert_array_equal(safe, q)
        assert report.to_dict() == {"joint_position": 0, "joint_velocity": 0}


def test_clip_mode_clips_into_the_range_then_rate_limits():
    # lift asks for 0.9 (range 0.5) at once: clipped to 0.5, reached at 0.2 per step; pan jumps 0.35 at 0.1.
    q = np.array([[0.35, 0.9], [0.35, 0.9], [0.35, 0.9], [0.35, 0.9]])
    safe, report = apply_joint_safety(q, Q0, LIMITS, CLIP)
    np.testing.assert_allclose(safe, [[0.1, 0.2], [0.2, 0.4], [0.3, 0.5], [0.35, 0.5]])
    assert report.joint_position == 4 and report.joint_velocity == 3


def test_clip_mode_limits_the_first_step_from_the_joint_state():
    safe, report = apply_joint_safety(np.array([[-0.5, 0.0]]), np.array([-0.2, 0.0]), LIMITS, CLIP)
    np.testing.assert_allclose(safe, [[-0.3, 0.0]])
    assert report.joint_velocity == 1


def test_reject_mode_names_the_action_and_the_joint():
    with pytest.raises(UnsafeActionError, match=r"action 1: joint 'lift' target 0.6000 lies outside its range"):
        apply_joint_safety(np.array([[0.0, 0.1], [0.0, 0.6]]), Q0, LIMITS, REJECT)
    with pytest.raises(UnsafeActionError, match=r"action 2: joint 'pan' step 0.1500 exceeds its velocity limit"):
        apply_joint_safety(np.array([[0.1, 0.0], [0.2, 0.0], [0.35, 0.0]]), Q0, LIMITS, REJECT)


def test_a_non_finite_or_misshapen_chunk_is_always_rejected():
    with pytest.raises(UnsafeActionError, match="non-finite"):
        apply_joint_safety(np.array([[np.nan, 0.0]]), Q0, LIMITS, CLIP)
    with pytest.raises(UnsafeActionError, match=r"expected shape \[H, 2\]"):
        apply_joint_safety(np.zeros((3, 3)), Q0, LIMITS, CLIP)
