"""Stores recorded with an observation stride: cameras rendered at some frames only, states and
actions dense; the datasets sample only the rendered frames, with the dense action chunks."""

import numpy as np
import pytest

from pointact.data import ChunkDataset, EpisodeStore, KeyframeDataset
from pointact.data.store import (
    OBSERVED_FLAG_KEY,
    EpisodeWriter,
    StoreMetadata,
    observation_steps,
    placeholder_observation,
)

from .conftest import make_actions, make_frame

LENGTHS = (13, 6, 9)
STRIDE = 4
KEYFRAMES = {0: [5, 12], 1: [5], 2: [3, 8]}


def _write_strided_store(path) -> dict[int, np.ndarray]:
    """Episodes of ``LENGTHS`` whose frames at ``t % STRIDE == 0`` and at the keyframes are rendered."""
    masks = {}
    with EpisodeWriter(path, StoreMetadata(fps=10, env="synthetic"), flush_every=4) as w:
        for e, n in enumerate(LENGTHS):
            mask = observation_steps(n, STRIDE, KEYFRAMES[e])
            masks[e] = mask
            actions = make_actions(n, e)
            w.begin_episode(f"task {e}", task=f"t{e}")
            last = None
            for t in range(n):
                obs = make_frame(t, e)
                if mask[t]:
                    last = obs
                else:
                    obs = placeholder_observation(obs["state"], last)
                flag = np.zeros(n, bool)
                flag[KEYFRAMES[e]] = True
                w.add_frame(obs, actions[t], {OBSERVED_FLAG_KEY: mask[t : t + 1], "keyframe": flag[t : t + 1]})
            w.end_episode(success=True)
    return masks


def test_observation_steps_render_every_kth_frame_and_the_keyframes():
    np.testing.assert_array_equal(np.flatnonzero(observation_steps(10, 4, [5, 9])), [0, 4, 5, 8, 9])
    assert observation_steps(5, 1).all()
    with pytest.raises(ValueError, match="stride must be >= 1"):
        observation_steps(5, 0)
    with pytest.raises(ValueError, match="outside"):
        observation_steps(5, 2, [5])


def test_chunk_dataset_samples_only_rendered_frames_with_dense_chunks(tmp_path):
    masks = _write_strided_store(tmp_path / "s.zarr")
    store = EpisodeStore(tmp_path / "s.zarr")
    assert store.num_frames == sum(LENGTHS)  # states and actions stay one row per step
    expected = np.concatenate([np.flatnonzero(masks[e]) + store.episode_starts[e] for e in range(len(LENGTHS))])
    np.testing.assert_array_equal(store.observed, np.concatenate([masks[e] for e in range(len(LENGTHS))]))
    ds = ChunkDataset(store, chunk_size=6)
    np.testing.assert_array_equal(ds.frames, expected)
    dense = store.lowdim("action")
    for i in range(len(ds)):
        s = ds[i]
        g = int(ds.frames[i])
        e, t = int(s["episode_index"]), int(s["frame_index"])
        assert masks[e][t] and np.any(s["images"]["front"] > 0)  # a rendered frame, never a placeholder
        n = LENGTHS[e]
        idx = np.arange(t, t + 6)
        np.testing.assert_array_equal(s["action"], dense[g - t + np.minimum(idx, n - 1)])
        np.testing.assert_array_equal(s["action_is_pad"], idx >= n)
        np.testing.assert_array_equal(s["action"][~s["action_is_pad"], 0], idx[idx < n])  # a_t .. a_{t+5}
    # the frames in between are placeholders: zero images and depths, their own state
    hidden = np.flatnonzero(~store.observed)
    frame = store.get_frame(int(hidden[0]))
    assert not frame["images"]["front"].any() and not frame["depths"]["front"].any()
    assert frame["state"][0] == store.frame_index[hidden[0]]


def test_keyframe_dataset_skips_frames_without_cameras(tmp_path):
    masks = _write_strided_store(tmp_path / "s.zarr")
    store = EpisodeStore(tmp_path / "s.zarr")
    every = KeyframeDataset(store, keyframe_key="keyframe", sample_frames="all")
    assert len(every) and store.observed[every.frames].all()
    np.testing.assert_array_equal(every.frames[:4], [0, 4, 5, 8])  # episode 0: observed frames before 12
    keyed = KeyframeDataset(store, keyframe_key="keyframe")  # frame 0 and the keyframes: all rendered
    np.testing.assert_array_equal(keyed.frames, [0, 5, 13, 19, 22])
    assert masks[0][5]


def test_a_store_without_the_flag_is_fully_observed(tiny_store):
    store = EpisodeStore(tiny_store)
    assert OBSERVED_FLAG_KEY not in store.extra_keys() and store.observed.all()
    assert len(ChunkDataset(store, chunk_size=3)) == store.num_frames
