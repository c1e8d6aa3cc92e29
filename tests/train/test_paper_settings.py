"""The paper's settings as the paper states them: image augmentation of the VLM view (one draw per
sample at training, none at evaluation), a held-out RLBench evaluation split (checked against the
training store), and the action-token-only VLM cross-attention of Eq. 5 in the paper configs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pointact.data.config import AugmentConfig, DataConfig
from pointact.data.datasets import make_dataset
from pointact.data.processor import Preprocessor, processor_transforms
from pointact.data.store import EpisodeStore, EpisodeWriter, StoreMetadata
from pointact.data.transforms import ImageJitter
from pointact.train.experiments import get_config, paper_augment

PAPER_RUNS = ("libero_spatial_pointact", "libero_long_pointact", "rlbench10_pointact", "so100_pointact",
              "ur5_keypose_pointact", "libero_spatial_pointact_no_image")
H, W = 20, 24


def _views(n: int = 3, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(30, 220, (H, W, 3), dtype=np.uint8) for _ in range(n)]


def _frame(t: int, e: int) -> dict:
    rng = np.random.default_rng(100 * e + t)
    cams = ("front", "wrist")
    return {"images": {c: rng.integers(30, 220, (H, W, 3), dtype=np.uint8) for c in cams},
            "K_cam": {c: np.array([[20.0, 0, 12], [0, 20.0, 10], [0, 0, 1]], np.float32) for c in cams},
            "T_world_cam": {c: np.eye(4, dtype=np.float32) for c in cams},
            "state": np.array([t, e], np.float32), "instruction": f"task {e}"}


@pytest.fixture
def store(tmp_path):
    md = StoreMetadata(fps=10, env="synthetic")
    with EpisodeWriter(tmp_path / "s.zarr", md) as w:
        for e, n in enumerate((4, 3)):
            w.add_episode([_frame(t, e) for t in range(n)], np.zeros((n, 2), np.float32), f"task {e}", seed=e)
    return tmp_path / "s.zarr"


def _image_data(root, augment: AugmentConfig) -> DataConfig:
    return DataConfig(root=str(root), chunk_size=2, use_points=False, vlm_cameras=("front", "wrist"), augment=augment,
                      seed=3)


def test_one_draw_per_sample_shared_by_its_views():
    jitter = paper_augment().image_transform()
    views = _views()
    same = [views[0], views[0].copy(), views[1]]
    out = jitter({"images": same}, np.random.default_rng(7))["images"]
    np.testing.assert_array_equal(out[0], out[1])  # identical views, identical result: one draw for both
    p = jitter.draw(np.random.default_rng(7))  # the sample's draw, applied to each view
    for view, got in zip(same, out, strict=True):
        np.testing.assert_array_equal(got, jitter.apply(view, p))
        assert got.dtype == np.uint8 and got.shape == view.shape
    assert not np.array_equal(out[2], views[1])  # it does change the view
    again = jitter({"images": same}, np.random.default_rng(7))["images"]
    assert all(np.array_equal(a, b) for a, b in zip(out, again, strict=True))  # a function of the rng alone
    other = jitter({"images": same}, np.random.default_rng(8))["images"]
    assert not np.array_equal(other[2], out[2])
    assert ImageJitter(0.0, 0.0)({"images": same}, np.random.default_rng(7))["images"] is same  # off: untouched
    assert jitter({"images": same}, None)["images"] is same  # no rng (inference): untouched


def test_training_samples_are_augmented_reproducibly_and_evaluation_is_not(store):
    data = _image_data(store, paper_augment())
    train, evaluation = make_dataset(data, train=True), make_dataset(data, train=False)
    raw = EpisodeStore(store).get_frame(0)["images"]
    first, again = train[0], train[0]
    for k, cam in enumerate(("front", "wrist")):
        assert not np.array_equal(first["images"][k], raw[cam])  # training: augmented
        np.testing.assert_array_equal(first["images"][k], again["images"][k])  # the sample's own draw, every read
        np.testing.assert_array_equal(evaluation[0]["images"][k], raw[cam])  # evaluation: the recorded view
    assert not np.array_equal(train[1]["images"][0], first["images"][0])
    # the inference chain a checkpoint runs (pointact eval / serve) has no image augmentation
    processor = train.processor
    assert not any(isinstance(t, ImageJitter) for t in Preprocessor(processor).transforms.transforms)
    assert any(isinstance(t, ImageJitter) for t in processor_transforms(processor, data.augment).transforms)
    off = make_dataset(_image_data(store, paper_augment(image_brightness=0.0, image_contrast=0.0,
                                                        image_saturation=0.0, image_crop_scale=1.0)), train=True)
    np.testing.assert_array_equal(off[0]["images"][0], raw["front"])


@pytest.mark.parametrize("name", PAPER_RUNS)
def test_paper_configs_augment_the_vlm_view_and_cross_attend_with_action_tokens_only(name):
    cfg = get_config(name)
    augment = cfg.data.augment
    assert augment.enabled and augment.augments_images and not cfg.vlm_cache_dir
    assert augment.image_crop_scale < 1 and augment.image_brightness > 0
    assert cfg.policy.cross_attn_points is False  # Eq. 5
    with pytest.raises(ValueError, match=r"vlm_cache_dir is set but data\.augment augments the VLM views"):
        get_config(name, ["--vlm_cache_dir=cache"])
    get_config(name, ["--vlm_cache_dir=cache", "--data.augment.image_brightness=0", "--data.augment.image_contrast=0",
                      "--data.augment.image_saturation=0", "--data.augment.image_crop_scale=1"])


def test_image_augmentation_settings_are_checked():
    with pytest.raises(ValueError, match=r"augment.image_\*: image crop_scale"):
        AugmentConfig(image_crop_scale=0.0)
    with pytest.raises(ValueError, match="saturation amplitude must be in"):
        AugmentConfig(image_saturation=1.5)
    assert AugmentConfig().augments_images is False  # the default (and the demo's) keeps views as recorded
    assert AugmentConfig(enabled=False, image_brightness=0.3).augments_images is False


# ---- the RLBench evaluation split ----


def _rlbench_store(path, seeds: list[int | None], states: list) -> str:
    md = StoreMetadata(fps=20, env="rlbench")
    with EpisodeWriter(path, md) as w:
        for e, (seed, state) in enumerate(zip(seeds, states, strict=True)):
            info = {"source": f"close_box/variation0/episode{e}"}
            if state is not None:
                info["random_seed"] = repr(state)  # what the RLBench importer keeps of Demo.random_seed
            w.add_episode([_frame(0, e)], np.zeros((1, 2), np.float32), "close the box", seed=seed, info=info)
    return str(path)


def test_eval_split_is_held_out_and_an_overlap_is_refused(tmp_path):
    from pointact.eval.rlbench import RLBENCH_EVAL_SEED_BASE, RLBenchEvalConfig, check_eval_split

    cfg = RLBenchEvalConfig(episodes_per_task=5)
    assert cfg.episode_seeds() == list(range(RLBENCH_EVAL_SEED_BASE, RLBENCH_EVAL_SEED_BASE + 5))
    explicit = RLBenchEvalConfig(seeds=(2_000_007, 2_000_003))
    assert explicit.episode_seeds() == [2_000_007, 2_000_003] and explicit.episodes_per_task == 2
    with pytest.raises(ValueError, match="distinct seeds"):
        RLBenchEvalConfig(seeds=(4, 4))

    advanced = np.random.RandomState(1_000_001)
    advanced.random_sample(5)  # a demo recorded mid-stream: not the state any seed gives
    store = _rlbench_store(tmp_path / "train.zarr", [RLBENCH_EVAL_SEED_BASE + 2, None, None, None],
                           [None, np.random.RandomState(RLBENCH_EVAL_SEED_BASE + 4).get_state(),
                            advanced.get_state(), None])
    with pytest.raises(ValueError, match="overlaps the training demonstrations") as err:
        check_eval_split(cfg.episode_seeds(), store)
    msg = str(err.value)
    assert f"seed {RLBENCH_EVAL_SEED_BASE + 2} = the seed of training episode 0" in msg
    assert f"seed {RLBENCH_EVAL_SEED_BASE + 4} = the random state training demo 1 was recorded from" in msg
    assert f"seed {RLBENCH_EVAL_SEED_BASE + 1} " not in msg and f"seed {RLBENCH_EVAL_SEED_BASE} " not in msg
    check_eval_split(explicit.episode_seeds(), store)  # disjoint: passes
    check_eval_split(range(RLBENCH_EVAL_SEED_BASE + 5, RLBENCH_EVAL_SEED_BASE + 50), store)


def test_evaluate_rlbench_checks_the_split_before_starting_the_simulator(tmp_path):
    from dataclasses import replace

    from pointact.envs.rlbench import RLBENCH_PROTOCOL
    from pointact.eval import evaluate
    from pointact.eval.rlbench import RLBENCH_EVAL_SEED_BASE

    store = _rlbench_store(tmp_path / "train.zarr", [RLBENCH_EVAL_SEED_BASE], [None])
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "train_config.json").write_text(json.dumps({"data": {"root": store}}))
    two = replace(RLBENCH_PROTOCOL, episodes_per_task=2)
    with pytest.raises(ValueError, match=f"seed {RLBENCH_EVAL_SEED_BASE} = the seed of training episode 0"):
        evaluate(ckpt, "rlbench", ["close_box"], two)
    with pytest.raises(ValueError, match=r"train_store .* is not a directory"):
        evaluate(ckpt, "rlbench", ["close_box"], two, train_store=str(tmp_path / "nowhere"))
    # a disjoint split gets past the check, to the simulator this machine does not have
    with pytest.raises(ImportError, match="CoppeliaSim"):
        evaluate(ckpt, "rlbench", ["close_box"], replace(two, first_seed=RLBENCH_EVAL_SEED_BASE + 1))
