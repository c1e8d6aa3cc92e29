"""The motion part of the keyframe rule on synthetic trajectories: path bends, contact onsets, the merge."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from pointact.data.keyframes import merge_keyframes, motion_onsets, path_bends

FPS = 80.0


def _segment(a, b, n):
    """``n`` frames from ``a`` toward ``b`` (``b`` excluded), metres."""
    return np.linspace(a, b, n, endpoint=False)


def _l_path():
    """Hand path: 20 frames along +x (10 cm), then 20 along +y (10 cm), then the end point; no stop."""
    p0, p1, p2 = np.array([0.0, 0.6, 0.2]), np.array([0.1, 0.6, 0.2]), np.array([0.1, 0.7, 0.2])
    return np.vstack([_segment(p0, p1, 20), _segment(p1, p2, 20), p2[None]])


def test_a_bent_path_gets_a_waypoint_at_the_bend_and_a_straight_one_none():
    path = _l_path()
    assert path_bends(path, tol_m=0.01) == [20]  # the corner frame
    rng = np.random.default_rng(0)
    noisy = path + rng.normal(0, 0.001, path.shape)  # 1 mm jitter stays under the 1 cm tolerance
    assert path_bends(noisy, tol_m=0.01) == [20]
    straight = np.vstack([_segment([0, 0.6, 0.2], [0.2, 0.6, 0.1], 30), np.repeat([[0.2, 0.6, 0.1]], 10, axis=0)])
    assert path_bends(straight, tol_m=0.005) == []  # a pause at the end adds no bend
    # a path that doubles back on itself bends at its far end (distance to the segment, not the line)
    back = np.vstack([_segment([0, 0.6, 0.2], [0.1, 0.6, 0.2], 10), _segment([0.1, 0.6, 0.2], [0.02, 0.6, 0.2], 10)])
    assert path_bends(back, tol_m=0.01) == [10]
    # the tolerance is what it says: every frame within it of the simplified polyline
    curve = np.stack([np.linspace(0, 0.2, 60), 0.6 + 0.1 * np.sin(np.linspace(0, np.pi, 60)), np.full(60, 0.2)], 1)
    for tol in (0.02, 0.005):
        kept = [0, *path_bends(curve, tol), len(curve) - 1]
        worst = max(_max_dist(curve[a : b + 1], curve[a], curve[b]) for a, b in itertools.pairwise(kept))
        assert worst <= tol
    assert len(path_bends(curve, 0.005)) > len(path_bends(curve, 0.02)) >= 1
    with pytest.raises(ValueError, match="tol_m > 0"):
        path_bends(curve, 0.0)


def _max_dist(points, a, b):
    seg = b - a
    t = np.clip((points - a) @ seg / (seg @ seg), 0, 1)
    return float(np.linalg.norm(points - a - t[:, None] * seg, axis=1).max())


def test_contact_onsets_are_where_a_resting_object_starts_to_move():
    n = 40
    obj = np.tile([0.0, 0.7, 0.02, 0.0, 0.0, 0.0], (n, 1))  # object 2 absent (constant)
    step = np.zeros(n)
    step[15:30] = 0.004  # pushed 4 mm per step over frames 15-29, rests over 30-33, pushed again from 34
    step[34:] = 0.004
    obj[:, 1] += np.cumsum(step)
    assert motion_onsets(obj, FPS, moving_speed=0.05) == [15, 34]
    assert motion_onsets(obj, FPS, moving_speed=0.05, min_rest=5) == [15]  # 4 frames of rest are too few
    assert motion_onsets(obj[:, :3] * 0, FPS, 0.05) == []
    with pytest.raises(ValueError, match="3 K"):
        motion_onsets(obj[:, :4], FPS, 0.05)


def test_merge_keeps_one_keyframe_per_cluster_by_priority():
    # a stop 2 frames before a gripper change is one pose: the gripper change stays
    assert merge_keyframes({3: [12], 2: [10, 30]}, 50, merge_gap=2) == [12, 30, 49]
    # a bend next to a stop: the stop stays, even when it comes first
    assert merge_keyframes({2: [20], 0: [21, 40]}, 50, merge_gap=2) == [20, 40, 49]
    # near-duplicate stops of equal priority: the later one stays
    assert merge_keyframes({2: [5, 6, 7]}, 20, merge_gap=2) == [7, 19]
    # the last frame always stays; merge_gap 0 only removes duplicates
    assert merge_keyframes({0: [47, 48], 3: [10, 10]}, 50, merge_gap=2) == [10, 49]
    assert merge_keyframes({0: [47, 48], 3: [10, 10]}, 50, merge_gap=0) == [10, 47, 48, 49]
    with pytest.raises(ValueError, match="outside"):
        merge_keyframes({0: [50]}, 50, merge_gap=2)


def test_metaworld_rule_adds_the_bend_of_a_motion_without_stops():
    from pointact.envs.metaworld.keyframes import metaworld_keyframes

    path = _l_path()  # 5 mm per step: moving (0.4 m/s) all the way, gripper open
    state = np.concatenate([path, np.ones((len(path), 1))], axis=1)
    action = np.tile([0.0, 0.0, 0.0, -1.0], (len(path), 1))
    assert metaworld_keyframes(state, action, bend_tol_m=None) == [len(path) - 1]  # pauses only: the end
    assert metaworld_keyframes(state, action) == [20, len(path) - 1]
    # an object the hand starts pushing at frame 30 adds that contact onset
    obj = np.tile([0.1, 0.68, 0.02, 0, 0, 0], (len(path), 1))
    obj[30:, 1] += np.arange(1, len(path) - 29) * 0.005
    assert metaworld_keyframes(state, action, obj) == [20, 30, len(path) - 1]
    with pytest.raises(ValueError, match="objects must be"):
        metaworld_keyframes(state, action, obj[:-1])
