"""Skill spans, progress labels and the gripper-event fallback, on known label arrays."""

import numpy as np
import pytest

from msgbench.data.skills import progress, segment_by_gripper, skill_timeouts, spans


def test_spans_and_progress_known_answer():
    labels = np.array([0, 0, 0, 0, 1, 1])
    assert spans(labels) == [(0, 4), (4, 6)]
    assert np.allclose(progress(labels), [0.25, 0.5, 0.75, 1.0, 0.5, 1.0])


def test_spans_reject_bad_labels():
    with pytest.raises(ValueError, match="non-decreasing"):
        spans(np.array([0, 1, 0]))
    with pytest.raises(ValueError, match="non-empty"):
        spans(np.array([]))


def test_gripper_fallback_splits_at_events():
    grip = np.array([1, 1, 1, -1, -1, -1, 1, 1])
    assert segment_by_gripper(grip).tolist() == [0, 0, 0, 1, 1, 1, 2, 2]
    assert segment_by_gripper(grip, n_skills=2).tolist() == [0, 0, 0, 1, 1, 1, 1, 1]
    assert segment_by_gripper(np.ones(5)).tolist() == [0] * 5  # push tasks: no event


def test_skill_timeouts_are_twice_the_longest_demo():
    a, b = np.array([0] * 4 + [1] * 3), np.array([0] * 6 + [1] * 2)
    assert skill_timeouts([a, b], 2) == [12, 6]
