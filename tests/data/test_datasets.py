"""Chunk / keyframe datasets, the transform chain, collate and statistics."""

import dataclasses
import logging

import numpy as np
import pytest
import torch

from pointact.data import (
    AugmentConfig,
    ChunkDataset,
    DataConfig,
    EpisodeStore,
    KeyframeDataset,
    collate_samples,
    compute_dataset_stats,
    make_dataset,
)
from pointact.data.transforms import Segment, StateActionLayout
from pointact.geometry import PointCloudConfig
from pointact.policy.normalize import compute_norm_stats


def test_chunks_pad_by_repeating_the_last_action_at_episode_ends(tiny_store):
    ds = ChunkDataset(tiny_store, chunk_size=4)  # episodes of length 5, 3, 7
    assert len(ds) == 15
    s = ds[3]  # episode 0, t = 3: a_3, a_4, then padding
    np.testing.assert_array_equal(s["action"][:, 0], [3, 4, 4, 4])
    np.testing.assert_array_equal(s["action_is_pad"], [False, False, True, True])
    s = ds[4]  # last frame of episode 0: never reaches into episode 1
    np.testing.assert_array_equal(s["action"][:, 1], [0, 0, 0, 0])
    np.testing.assert_array_equal(s["action_is_pad"], [False, True, True, True])
    s = ds[8]  # first frame of episode 2 (length 7): full chunk, no padding
    np.testing.assert_array_equal(s["action"][:, 0], [0, 1, 2, 3])
    np.testing.assert_array_equal(s["action"][:, 1], [2, 2, 2, 2])
    assert not s["action_is_pad"].any() and s["action"].dtype == np.float32
    np.testing.assert_array_equal(s["state"], [0, 2, 0.5, -1])
    sub = ChunkDataset(tiny_store, chunk_size=2, episodes=[1])
    assert len(sub) == 3 and sub[0]["episode_index"] == 1
    with pytest.raises(ValueError, match="has 3 episodes"):
        ChunkDataset(tiny_store, 2, episodes=[3])


def test_keyframe_targets(tiny_store):
    ds = KeyframeDataset(tiny_store, keyframes={0: [2, 4], 2: [1, 6]}, episodes=[0, 2])
    np.testing.assert_array_equal(ds.frames, [0, 2, 8, 9])
    np.testing.assert_array_equal(ds.target_frames, [2, 4, 9, 14])
    s = ds[1]
    assert s["action"].shape == (1, 3) and s["action"][0, 0] == 4 and not s["action_is_pad"].any()
    dense = KeyframeDataset(tiny_store, find_keyframes=lambda ep: [2, ep["length"] - 1], sample_frames="all",
                            episodes=[0])
    np.testing.assert_array_equal(dense.frames, [0, 1, 2, 3])
    np.testing.assert_array_equal(dense.target_frames, [2, 2, 4, 4])


def test_discover_keyframes_shared_rule():
    from pointact.data.keyframes import discover_keyframes, keyframe_flags

    grip = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1])
    vel = np.ones((13, 2))
    vel[6] = 0.0  # a stop with the gripper steady
    assert discover_keyframes(grip, vel, debounce=2) == [3, 6, 10, 12]
    assert discover_keyframes(grip) == [3, 10, 12]  # no velocities: gripper changes + last frame
    # the last two adjacent: the earlier one is dropped
    assert discover_keyframes(grip[:12], vel[:12], debounce=2) == [3, 6, 11]
    # merge_gap: a keyframe with the next within that many frames is dropped (a stop 2 frames before a grasp)
    early = np.ones((13, 2))
    early[3] = 0.0  # the arm stops 2 frames before the gripper closes at 5, which opens again at 9
    grip_late = np.array([1, 1, 1, 1, 1, 0, 0, 0, 0, 1, 1, 1, 1])
    assert discover_keyframes(grip_late, early, debounce=1) == [3, 5, 9, 12]
    assert discover_keyframes(grip_late, early, debounce=1, merge_gap=2) == [5, 9, 12]
    assert discover_keyframes(grip_late, early, debounce=1, merge_gap=1) == [3, 5, 9, 12]
    assert discover_keyframes(grip_late, early, debounce=1, merge_gap=3) == [5, 12]  # the last frame stays
    with pytest.raises(ValueError, match="merge_gap"):
        discover_keyframes(grip, vel, merge_gap=-1)
    np.testing.assert_array_equal(np.flatnonzero(keyframe_flags(13, [3, 10, 12])), [3, 10, 12])
    with pytest.raises(ValueError, match="outside"):
        keyframe_flags(5, [7])


# ----------------------------------------------------------------------------- rotation augmentation
LAYOUT = StateActionLayout(
    state=(Segment("position", 0, 3), Segment("rotation", 3, 7, "quat"), Segment("gripper", 7, 8)),
    action=(Segment("delta", 0, 3), Segment("position", 3, 6), Segment("rotation", 6, 9, "euler"),
            Segment("delta_rotation", 9, 12, "axis_angle"), Segment("gripper", 12, 13)),
)
CENTRE = np.array([0.3, -0.2, 0.0])


def _scene_sample(obj_pos, obj_yaw, ee_pos, ee_yaw, table_yaw, H=3):
    """Ground truth of a toy scene: points (table + elongated object) and the expert's actions."""
    from pointact.geometry import rotations as rot

    g = np.random.default_rng(0)
    obj_local = g.uniform([-0.1, -0.02, 0.0], [0.1, 0.02, 0.05], size=(200, 3))
    table_local = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 11), np.linspace(-0.3, 0.3, 7), [0.0]), -1).reshape(-1, 3)
    pts = np.concatenate([obj_local @ rot.yaw_matrix(obj_yaw).T + obj_pos,
                          table_local @ rot.yaw_matrix(table_yaw).T + CENTRE])
    R_ee = rot.yaw_matrix(ee_yaw) @ rot.euler_to_matrix(np.array([np.pi, 0, 0]))
    grasp = rot.yaw_matrix(obj_yaw) @ rot.euler_to_matrix(np.array([np.pi, 0, 0]))
    d_rot = grasp @ R_ee.T  # world-frame increment taking the hand to the grasp orientation
    target = obj_pos + np.array([0, 0, 0.1])
    act = np.concatenate([target - ee_pos, target, rot.matrix_to_euler(grasp), rot.matrix_to_axis_angle(d_rot), [1.0]])
    state = np.concatenate([ee_pos, rot.matrix_to_quat(R_ee), [0.0]])
    return {"coord": pts.astype(np.float32), "feat": np.concatenate([pts, np.full_like(pts, 0.5)], 1).astype(np.float32),
            "state": state.astype(np.float32), "action": np.tile(act, (H, 1)).astype(np.float32)}


def test_yaw_augmentation_commutes_with_the_scene():
    from pointact.data.transforms import RandomYawRotation
    from pointact.geometry import rotations as rot

    p, th, e, ee_yaw, tab = np.array([0.5, 0.1, 0.02]), 0.3, np.array([0.2, -0.3, 0.4]), -0.4, 0.1
    sample = _scene_sample(p, th, e, ee_yaw, tab)
    aug = RandomYawRotation(LAYOUT, tuple(CENTRE), max_yaw_rad=np.pi, feature_slices={"xyz": slice(0, 3)})
    out = aug(sample, np.random.default_rng(7))
    phi = float(out["aug_yaw_rad"])
    assert abs(phi) > 0.05
    Rz = rot.yaw_matrix(phi)
    truth = _scene_sample(Rz @ (p - CENTRE) + CENTRE, th + phi, Rz @ (e - CENTRE) + CENTRE, ee_yaw + phi, tab + phi)
    np.testing.assert_allclose(out["coord"], truth["coord"], atol=1e-5)
    np.testing.assert_allclose(out["feat"], truth["feat"], atol=1e-5)
    np.testing.assert_allclose(out["action"][:, :6], truth["action"][:, :6], atol=1e-5)
    np.testing.assert_allclose(out["action"][:, 12], truth["action"][:, 12])
    for sl, to_m in ((slice(6, 9), rot.euler_to_matrix), (slice(9, 12), rot.axis_angle_to_matrix)):
        np.testing.assert_allclose(to_m(out["action"][:, sl].astype(np.float64)),
                                   to_m(truth["action"][:, sl].astype(np.float64)), atol=1e-5)
    np.testing.assert_allclose(out["state"][:3], truth["state"][:3], atol=1e-5)
    np.testing.assert_allclose(rot.quat_to_matrix(out["state"][3:7].astype(np.float64)),
                               rot.quat_to_matrix(truth["state"][3:7].astype(np.float64)), atol=1e-5)
    # The target stays put relative to the object seen in the cloud.
    rel0 = sample["action"][0, 3:6] - sample["coord"][:200].mean(0)
    rel1 = out["action"][0, 3:6] - out["coord"][:200].mean(0)
    np.testing.assert_allclose(rel1, Rz @ rel0, atol=1e-5)
    # Inputs are not mutated; no rng -> identity.
    np.testing.assert_array_equal(sample["coord"], _scene_sample(p, th, e, ee_yaw, tab)["coord"])
    assert aug(sample, None) is sample


def test_end_effector_offsets_stay_consistent_under_yaw_and_translation():
    """feat's ``ee`` columns (point - hand) must equal xyz - state position after any augmentation."""
    from pointact.data.transforms import Compose, RandomTranslation, RandomYawRotation

    sample = _scene_sample(np.array([0.5, 0.1, 0.02]), 0.3, np.array([0.2, -0.3, 0.4]), -0.4, 0.1)
    sample["feat"] = np.concatenate([sample["feat"], sample["coord"] - sample["state"][:3]], 1)
    slices = {"xyz": slice(0, 3), "rgb": slice(3, 6), "ee": slice(6, 9)}
    aug = Compose((RandomYawRotation(LAYOUT, tuple(CENTRE), max_yaw_rad=np.pi, feature_slices=slices),
                   RandomTranslation(LAYOUT, (0.05, 0.05, 0.02), feature_slices=slices)))
    out = aug(sample, np.random.default_rng(11))
    assert abs(float(out["aug_yaw_rad"])) > 0.05
    assert not np.allclose(out["feat"][:, 6:9], sample["feat"][:, 6:9], atol=1e-3)  # they did rotate
    np.testing.assert_allclose(out["feat"][:, 6:9], out["feat"][:, :3] - out["state"][:3], atol=1e-5)


def test_translation_moves_positions_not_deltas():
    from pointact.data.transforms import RandomTranslation

    sample = _scene_sample(np.array([0.5, 0.1, 0.02]), 0.3, np.array([0.2, -0.3, 0.4]), 0.0, 0.0)
    out = RandomTranslation(LAYOUT, (0.05, 0.05, 0.01))(sample, np.random.default_rng(3))
    t = out["coord"][0] - sample["coord"][0]
    assert np.linalg.norm(t) > 1e-3 and np.all(np.abs(t) <= [0.05, 0.05, 0.01])
    np.testing.assert_allclose(out["coord"] - sample["coord"], np.broadcast_to(t, sample["coord"].shape), atol=1e-6)
    np.testing.assert_allclose(out["state"][:3] - sample["state"][:3], t, atol=1e-6)
    np.testing.assert_allclose(out["action"][:, 3:6] - sample["action"][:, 3:6], np.broadcast_to(t, (3, 3)), atol=1e-6)
    np.testing.assert_array_equal(out["action"][:, :3], sample["action"][:, :3])
    np.testing.assert_array_equal(out["action"][:, 6:], sample["action"][:, 6:])


def test_layout_validation():
    with pytest.raises(ValueError, match="overlap"):
        StateActionLayout(state=(Segment("position", 0, 3), Segment("delta", 2, 5)))
    with pytest.raises(ValueError, match="quat rotation spans 4"):
        Segment("rotation", 0, 3, "quat")
    lay = StateActionLayout.from_dict(LAYOUT.to_dict())
    assert lay == LAYOUT


# ----------------------------------------------------------------------------- pipeline end to end
def _cfg(tiny_store, **kw):
    pc = PointCloudConfig((-0.5, -0.5, -0.01), (0.5, 0.5, 0.3), voxel_size_m=0.02, max_points=256)
    layout = StateActionLayout(state=(), action=(Segment("delta", 0, 3),))
    return DataConfig(root=str(tiny_store), chunk_size=4, point_cloud=pc, vlm_cameras=("front",), image_size=16,
                      layout=layout, seed=0, **kw)


def test_make_dataset_collate_and_dataloader(tiny_store):
    cfg = _cfg(tiny_store)
    ds = make_dataset(cfg, train=True)
    s = ds[0]
    assert set(s) >= {"coord", "feat", "state", "action", "action_is_pad", "images", "instruction"}
    assert "depths" not in s and "K_cam" not in s
    assert s["images"][0].shape == (16, 16, 3) and len(s["images"]) == 1
    assert (s["coord"] >= np.array([-0.6, -0.6, -0.1])).all()
    np.testing.assert_array_equal(ds[0]["coord"], s["coord"])  # seeded: same sample for the same (epoch, i)
    ds.set_epoch(1)
    assert not np.array_equal(ds[0]["coord"], s["coord"])
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=collate_samples, num_workers=0)
    batch = next(iter(loader))
    n = [len(ds[i]["coord"]) for i in range(3)]
    assert batch["offset"].tolist() == np.cumsum(n).tolist() and batch["offset"].dtype == torch.int64
    assert batch["coord"].shape == (sum(n), 3) and batch["feat"].shape == (sum(n), 6)
    assert batch["state"].shape == (3, 4) and batch["action"].shape == (3, 4, 3)
    assert batch["action_is_pad"].dtype == torch.bool and batch["instruction"] == ["task 0"] * 3
    assert len(batch["images"]) == 3 and batch["images"][0][0].dtype == np.uint8
    # Inference chain: no augmentation, deterministic, and the cloud is exactly make_point_cloud's.
    from pointact.data.processor import Preprocessor
    from pointact.geometry import make_point_cloud

    raw = EpisodeStore(tiny_store).get_frame(2)
    a = Preprocessor(ds.processor).sample(raw)
    coord, feat = make_point_cloud(raw, cfg.point_cloud)
    np.testing.assert_array_equal(a["coord"], coord)
    np.testing.assert_array_equal(a["feat"], feat)


def test_task_repeat_oversamples_whole_episodes_for_training_only(tiny_store, caplog):
    # episodes 0, 1, 2 of tasks t0, t1, t2 have 5, 3, 7 frames
    cfg = _cfg(tiny_store, task_repeat={"t1": 3})
    ds = make_dataset(cfg, train=True)
    assert ds.episodes.tolist() == [0, 1, 1, 1, 2] and len(ds) == 5 + 3 * 3 + 7
    frames = ds.frames.tolist()
    assert frames.count(5) == 3 and frames.count(0) == 1  # frame 5 opens episode 1
    assert ds.frames[5] == ds.frames[8] == 5  # the same frame twice, each with its own augmentation draws
    assert not np.array_equal(ds[5]["coord"], ds[8]["coord"])
    assert len(make_dataset(cfg, train=False)) == 15  # evaluation reads each frame once
    sub = make_dataset(_cfg(tiny_store, task_repeat={"t2": 2}, episodes=(1, 2)), train=True)
    assert sub.episodes.tolist() == [1, 2, 2]
    with caplog.at_level("WARNING", logger="pointact.data.datasets"):  # a task the store lacks: named, not repeated
        absent = make_dataset(_cfg(tiny_store, task_repeat={"pick-place": 2, "t1": 2}), train=True)
    assert absent.episodes.tolist() == [0, 1, 1, 2]
    assert "['pick-place'] that the store" in caplog.text and "(its tasks: ['t0', 't1', 't2'])" in caplog.text
    with pytest.raises(ValueError, match="out of range: the store"):
        make_dataset(_cfg(tiny_store, task_repeat={"t2": 2}, episodes=(1, 5)))
    assert make_dataset(_cfg(tiny_store, task_repeat={"t2": 2}, episodes=()), train=True).episodes.tolist() == []
    with pytest.raises(ValueError, match="integers >= 1"):
        _cfg(tiny_store, task_repeat={"t1": 0})
    assert DataConfig.from_dict(cfg.to_dict()) == cfg


def test_collate_mixed_sizes_and_vlm_tokens():
    samples = []
    for n, L in ((5, 2), (9, 4)):
        samples.append({"coord": np.random.rand(n, 3), "feat": np.random.rand(n, 6), "state": np.zeros(2),
                        "instruction": "x", "images": [], "vlm_tokens": np.ones((L, 8))})
    b = collate_samples(samples)
    assert b["offset"].tolist() == [5, 14] and b["vlm_tokens"].shape == (2, 4, 8)
    assert b["vlm_mask"].tolist() == [[True, True, False, False], [True] * 4]
    samples[1]["state"] = np.zeros(3)
    with pytest.raises(ValueError, match="different state shapes"):
        collate_samples(samples)


def test_dataset_stats_match_frames(tiny_store):
    stats = compute_dataset_stats(tiny_store)
    s = EpisodeStore(tiny_store)
    ref = compute_norm_stats(s.lowdim("action"))
    np.testing.assert_allclose(stats["action"].mean, ref.mean)
    np.testing.assert_allclose(stats["action"].q99, ref.q99)
    assert stats["state"].mean.shape == (4,)
    sub = compute_dataset_stats(tiny_store, keys=("action",), episodes=[1])
    np.testing.assert_allclose(sub["action"].mean, [1, 1, 101])


def test_config_validation_and_round_trip(tiny_store):
    cfg = _cfg(tiny_store)
    assert DataConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="chunk_size=1"):
        DataConfig(chunk_size=4, keyframes_from="kf")
    with pytest.raises(ValueError, match="max_yaw_rad"):
        AugmentConfig(max_yaw_rad=4.0)
    assert cfg.yaw_centre() == (0.0, 0.0, 0.145)
    with pytest.raises(ValueError, match=r"data\.root"):
        make_dataset(DataConfig())


def test_jitters_stay_bounded_and_normals_rotate():
    from pointact.data.transforms import ColorJitter, ImageJitter, PointJitter, RandomYawRotation

    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 1, (500, 3)).astype(np.float32)
    normals = np.tile(np.array([[1.0, 0.0, 0.0]], np.float32), (500, 1))
    feat = np.concatenate([xyz, rng.uniform(0, 1, (500, 3)), normals], 1).astype(np.float32)
    sl = {"xyz": slice(0, 3), "rgb": slice(3, 6), "normal": slice(6, 9)}
    sample = {"coord": xyz, "feat": feat, "images": [np.full((4, 4, 3), 250, np.uint8)]}
    j = PointJitter(0.01, 0.02, sl)(sample, rng)
    d = j["coord"] - xyz
    assert 0 < np.abs(d).max() <= 0.02 + 1e-7
    np.testing.assert_allclose(j["feat"][:, :3], j["coord"])
    c = ColorJitter(0.5, 0.5, 0.2, sl)(sample, rng)
    assert c["feat"][:, 3:6].min() >= 0 and c["feat"][:, 3:6].max() <= 1
    assert not np.allclose(c["feat"][:, 3:6], feat[:, 3:6])
    np.testing.assert_array_equal(c["feat"][:, 6:], normals)
    im = ImageJitter(0.3, 0.3)(sample, rng)
    assert im["images"][0].dtype == np.uint8 and im["images"][0].max() <= 255
    r = RandomYawRotation(StateActionLayout(), max_yaw_rad=np.pi, feature_slices=sl)(sample, rng)
    yaw = float(r["aug_yaw_rad"])
    np.testing.assert_allclose(r["feat"][:, 6:], np.tile([[np.cos(yaw), np.sin(yaw), 0]], (500, 1)), atol=1e-6)


def test_dataloader_worker_processes_match_serial_reads(tiny_store):
    ds = ChunkDataset(tiny_store, chunk_size=3)
    ds[0]  # the parent has opened the store before the workers fork
    loader = torch.utils.data.DataLoader(ds, batch_size=5, num_workers=2, collate_fn=collate_samples)
    actions = torch.cat([b["action"] for b in loader])
    serial = np.stack([ds[i]["action"] for i in range(len(ds))])
    np.testing.assert_array_equal(actions.numpy(), serial)


def test_feature_stats_cover_evenly_spaced_samples():
    from pointact.data import compute_feature_stats

    samples = [{"feat": np.full((3 + i, 2), [i, -2.0 * i], np.float32)} for i in range(10)]
    every = compute_feature_stats(samples, max_samples=100)
    all_rows = np.concatenate([s["feat"] for s in samples])
    np.testing.assert_allclose(every.mean, all_rows.mean(0), rtol=1e-6)
    np.testing.assert_allclose(every.std, all_rows.std(0), rtol=1e-6)
    two = compute_feature_stats(samples, max_samples=2)  # the first and the last sample
    np.testing.assert_allclose(two.mean, np.concatenate([samples[0]["feat"], samples[9]["feat"]]).mean(0), rtol=1e-6)
    with pytest.raises(ValueError, match="dataset is empty"):
        compute_feature_stats([])


def _same_sample(x: dict, y: dict) -> None:
    assert x.keys() == y.keys()
    for k, vx in x.items():
        vy = y[k]
        if isinstance(vx, np.ndarray):
            np.testing.assert_array_equal(vx, vy, err_msg=k)
        elif isinstance(vx, list):
            assert len(vx) == len(vy) and all(np.array_equal(a, b) for a, b in zip(vx, vy)), k
        else:
            assert vx == vy, k


def test_split_cloud_chain_makes_the_one_shot_chains_samples(tiny_store):
    """The processor's chain voxelizes, selects the VLM views and drops the camera keys before it
    samples and augments the cloud; the samples are those of the one-shot ``PointCloud`` chain with
    the views last, draw for draw."""
    from pointact.data.transforms import (
        Compose,
        DropKeys,
        PointCloud,
        SampleCloud,
        SelectImages,
        VoxelizeCloud,
    )

    ds = make_dataset(dataclasses.replace(_cfg(tiny_store), frame_cache_mb=0), train=True)
    chain = list(ds.transforms.transforms)
    names = [type(t).__name__ for t in chain]
    assert names.index("VoxelizeCloud") < names.index("SelectImages") < names.index("SampleCloud")
    one_shot = [PointCloud(t.config) if isinstance(t, VoxelizeCloud) else t for t in chain
                if not isinstance(t, (SelectImages, DropKeys, SampleCloud))]
    one_shot = Compose((*one_shot, *[t for t in chain if isinstance(t, (SelectImages, DropKeys))]))
    for i in range(len(ds)):
        g = int(ds.frames[i])
        raw = ds.store.get_frame(g)
        raw["action"], raw["action_is_pad"] = ds.action_chunk(g)
        _same_sample(one_shot(dict(raw), ds._rng(i)), ds.transforms(dict(raw), ds._rng(i)))


def test_frame_cache_holds_all_estimates_from_the_frames_cached_size(tiny_store):
    """The trainer's test for "the worker's cache holds every frame": mean size of probed frames x frames."""
    probe = make_dataset(dataclasses.replace(_cfg(tiny_store), frame_cache_mb=64), train=True)
    for i in range(len(probe)):
        probe[i]
    per_frame_mb = probe.frame_cache.nbytes / len(probe.frame_cache.entries) / 2**20
    total_mb = per_frame_mb * len(probe)
    fits = make_dataset(dataclasses.replace(_cfg(tiny_store), frame_cache_mb=1.5 * total_mb), train=True)
    tight = make_dataset(dataclasses.replace(_cfg(tiny_store), frame_cache_mb=0.9 * total_mb), train=True)
    off = make_dataset(dataclasses.replace(_cfg(tiny_store), frame_cache_mb=0), train=True)
    assert fits.frame_cache_holds_all() and not tight.frame_cache_holds_all() and not off.frame_cache_holds_all()
    assert fits.frame_cache.entries == {}  # probing caches nothing


def test_frame_cache_keeps_samples_and_skips_the_store(tiny_store):
    cached = make_dataset(dataclasses.replace(_cfg(tiny_store), frame_cache_mb=64), train=True)
    plain = make_dataset(dataclasses.replace(_cfg(tiny_store), frame_cache_mb=0), train=True)
    assert plain._prefix is None and [type(t).__name__ for t in cached._prefix.transforms] == [
        "StoredDepth", "VoxelizeCloud", "SelectImages", "DropKeys"]
    first = [cached[i] for i in range(len(cached))]
    assert len(cached.frame_cache.entries) == len(cached) and cached.frame_cache.nbytes > 0
    for epoch in (0, 1):
        cached.set_epoch(epoch)
        plain.set_epoch(epoch)
        for i in range(len(plain)):
            _same_sample(plain[i], cached[i])
    first[0]["images"][0][:] = 0  # a caller writing into a sample (a cached VLM view) does not reach the cache
    cached.set_epoch(0)
    plain.set_epoch(0)
    _same_sample(plain[0], cached[0])

    def no_reads(g):
        raise AssertionError(f"frame {g} was read from the store again")

    cached.store.get_frame = no_reads  # every frame is cached: the store is not read any more
    cached.set_epoch(3)
    plain.set_epoch(3)
    for i in range(len(plain)):
        _same_sample(plain[i], cached[i])
    # a worker process starts with an empty cache, not a pickled copy of the parent's
    import pickle

    assert pickle.loads(pickle.dumps(make_dataset(_cfg(tiny_store), train=True))).frame_cache.entries == {}
    # the cap: a tiny cache holds what fits and serves the rest from the store
    capped = make_dataset(dataclasses.replace(_cfg(tiny_store), frame_cache_mb=1e-3), train=True)
    capped.set_epoch(3)
    for i in range(len(capped)):
        _same_sample(plain[i], capped[i])
    assert capped.frame_cache.nbytes <= 1e-3 * 2**20 and len(capped.frame_cache.entries) < len(capped)
    with pytest.raises(ValueError, match="frame_cache_mb must be >= 0"):
        dataclasses.replace(_cfg(tiny_store), frame_cache_mb=-1)


def test_frame_cache_export_hands_the_full_cache_to_another_process(tiny_store, tmp_path, caplog):
    """How the trainer takes a warm cache from its data worker: the worker's dataset writes its cache
    once it holds every frame (not before), and a dataset adopting the file serves every sample as
    the store would, without reading the store."""
    cfg = dataclasses.replace(_cfg(tiny_store), frame_cache_mb=64)
    path = tmp_path / "frames.pkl"
    worker = make_dataset(cfg, train=True)
    worker.export_frame_cache_to(path)
    order = np.random.default_rng(0).permutation(len(worker))
    for i in order[:-1]:
        worker[int(i)]
        assert not path.exists()
    worker[int(order[-1])]
    assert path.exists() and not list(tmp_path.glob("*.tmp"))
    mtime = path.stat().st_mtime_ns
    worker[0]  # written once
    assert path.stat().st_mtime_ns == mtime

    trainer_side, plain = make_dataset(cfg, train=True), make_dataset(dataclasses.replace(cfg, frame_cache_mb=0))

    def no_reads(g):
        raise AssertionError(f"frame {g} was read from the store")

    trainer_side.adopt_frame_cache(path)
    trainer_side.store.get_frame = no_reads
    for epoch in (0, 2):
        trainer_side.set_epoch(epoch)
        plain.set_epoch(epoch)
        for i in range(len(plain)):
            _same_sample(plain[i], trainer_side[i])

    other = make_dataset(dataclasses.replace(cfg, episodes=(0, 2)), train=True)
    with pytest.raises(ValueError, match="another dataset"):
        other.adopt_frame_cache(path)
    capped = make_dataset(dataclasses.replace(cfg, frame_cache_mb=1e-3), train=True)  # never holds every frame
    capped.export_frame_cache_to(tmp_path / "capped.pkl")
    for i in range(len(capped)):
        capped[i]
    assert not (tmp_path / "capped.pkl").exists()
    unwritable = make_dataset(cfg, train=True)  # a failed write costs a warning, not the sample
    unwritable.export_frame_cache_to(tmp_path / "missing" / "frames.pkl")
    with caplog.at_level(logging.WARNING, logger="pointact.data.frame_cache"):
        for i in range(len(unwritable)):
            unwritable[i]
    assert "could not export the frame cache" in caplog.text and not (tmp_path / "missing").exists()


def test_settled_gripper_moves_the_change_to_the_slowest_frame():
    from pointact.data import keyframes

    commanded = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, 0], bool)  # close commanded at frame 3
    opening = np.array([8, 8, 8, 8, 6, 4, 2, 1, 1, 1], float)  # settled at frame 8 (change < 0.5)
    speed = np.array([5, 5, 5, 4, 3, 1, 2, 3, 3, 3], float)  # the hand is slowest at frame 5
    grip = keyframes.settled_gripper_open(commanded, opening, speed, settle_tol=0.5)
    assert grip.tolist() == [True] * 5 + [False] * 5
    with pytest.raises(ValueError, match="must all be"):
        keyframes.settled_gripper_open(commanded, opening[:-1], speed, 0.5)


def test_a_closing_hand_that_never_pauses_closes_at_the_bottom_of_its_descent():
    """The hand-insert expert closes while it descends at a near-flat speed and carries the object
    off: the slowest frame is the command itself, above the object; the grasp is the lowest frame."""
    from pointact.data import keyframes

    commanded = np.array([1, 1, 0, 0, 0, 0, 0, 0, 0, 0], bool)  # close commanded at frame 2, 5 cm up
    opening = np.array([9, 9, 9, 8, 7, 6, 5, 4, 3, 3], float)  # the fingers close slowly, settled at 9
    speed = np.array([5, 5, 4.0, 4.1, 4.2, 4.3, 4.2, 4.1, 4.2, 4.3])  # never under the stop speed (1)
    height = np.array([9, 8, 7, 6, 5, 4, 3, 3.5, 4, 5], float)  # the descent ends at frame 6
    slowest = keyframes.settled_gripper_open(commanded, opening, speed, settle_tol=0.5, stop_speed=1.0)
    assert slowest.tolist() == [True, True] + [False] * 8  # without heights: the command frame
    grasp = keyframes.settled_gripper_open(commanded, opening, speed, settle_tol=0.5, stop_speed=1.0, height=height)
    assert grasp.tolist() == [True] * 6 + [False] * 4
    # the slowest frame near the bottom, not the lowest (the push expert's descent flattens while it
    # already pushes: its lowest frame is 2 cm along the push)
    near = keyframes.settled_gripper_open(commanded, opening, speed, settle_tol=0.5, stop_speed=1.0, height=height,
                                          bottom_tol=1.0)
    assert near.tolist() == [True] * 7 + [False] * 3
    # a release keeps the slowest frame (opening in the air is no grasp), and so does a hand that pauses
    release = keyframes.settled_gripper_open(~commanded, opening[::-1], speed, settle_tol=0.5, stop_speed=1.0,
                                             height=height)
    assert release.tolist() == [False, False] + [True] * 8
    # a pause near the bottom is the grasp (not the slowest frame there) ...
    paused = keyframes.settled_gripper_open(commanded, opening, np.r_[speed[:6], 0.5, speed[7:]], settle_tol=0.5,
                                            stop_speed=1.0, height=height, bottom_tol=1.0)
    assert paused.tolist() == [True] * 6 + [False] * 4
    # ... a slow frame above it is not: the handle-pull-side hand bounces while the fingers close at
    # part effort, and the turn of the bounce, 3 cm up, is its first slow frame
    bounce = keyframes.settled_gripper_open(commanded, opening, np.r_[speed[:4], 0.5, speed[5:]], settle_tol=0.5,
                                            stop_speed=1.0, height=height)
    assert bounce.tolist() == [True] * 6 + [False] * 4
    with pytest.raises(ValueError, match="height must be"):
        keyframes.settled_gripper_open(commanded, opening, speed, 0.5, height=height[:-1])


def test_a_creeping_hand_is_one_stop():
    from pointact.data import keyframes

    still = np.zeros(40, bool)
    still[5:26] = True  # a 21-frame creep ...
    still[30:33] = True  # ... then a real pause after moving again
    stops = [5, 10, 15, 20, 25, 30]  # the debounced stop detections (every 5 frames while slow)
    assert keyframes.last_of_slow_runs(stops, still) == [25, 30]
    assert keyframes.last_of_slow_runs([3, 8, 39], still) == [3, 8, 39]  # frames outside runs stay
    assert keyframes.last_of_slow_runs([7], still) == [7]
    with pytest.raises(ValueError, match="ascending"):
        keyframes.last_of_slow_runs([10, 5], still)


@pytest.mark.parametrize(("damage", "message"), [
    (lambda p: p.write_bytes(p.read_bytes()[:100]), r"is not a whole frame cache \((UnpicklingError|EOFError)"),
    (lambda p: p.write_bytes(b"not a pickle at all"), r"is not a whole frame cache \(UnpicklingError"),
    (lambda p: p.write_bytes(__import__("pickle").dumps([1, 2])), r"is not a whole frame cache \(TypeError"),
    (lambda p: p.write_bytes(__import__("pickle").dumps({"frames": [], "cache": 3, "bytes": 0})),
     r"its 'cache' is a int, not a dict"),
    (lambda p: p.unlink(), r"is not a whole frame cache \(FileNotFoundError"),
], ids=["truncated", "garbage", "not-a-dict", "cache-not-a-dict", "missing"])
def test_a_damaged_frame_cache_file_is_refused_naming_it(tiny_store, tmp_path, damage, message):
    """``adopt_frame_cache`` on a damaged export: a ValueError naming the file, and the dataset keeps
    its own cache and serves the samples the store gives."""
    cfg = dataclasses.replace(_cfg(tiny_store), frame_cache_mb=64)
    path = tmp_path / "frames.pkl"
    worker = make_dataset(cfg, train=True)
    worker.export_frame_cache_to(path)
    for i in range(len(worker)):
        worker[i]
    assert path.exists()
    damage(path)
    trainer_side, plain = make_dataset(cfg, train=True), make_dataset(dataclasses.replace(cfg, frame_cache_mb=0))
    with pytest.raises(ValueError, match=message) as info:
        trainer_side.adopt_frame_cache(path)
    assert str(path) in str(info.value)
    for i in range(len(plain)):
        _same_sample(plain[i], trainer_side[i])
