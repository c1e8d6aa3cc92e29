"""TrainConfig validation, typed overrides with nearest-field hints, the experiment registry."""

from __future__ import annotations

import itertools
import json
import math

import pytest

from pointact.train.config import OptimConfig, ScheduleConfig, TrainConfig, config_fingerprint, diff_dicts
from pointact.train.experiments import EXPERIMENTS, get_config
from pointact.train.optim import lr_at
from pointact.train.overrides import apply_overrides, parse_override_args

PAPER = [
    "libero_spatial_pointact", "libero_object_pointact", "libero_goal_pointact", "libero_long_pointact",
    "rlbench10_pointact", "libero_spatial_gr00t", "libero_spatial_gr00t_point", "libero_spatial_gr00t_multiscale_64",
    "libero_spatial_gr00t_multiscale_128", "libero_spatial_pointact_no_image", "libero_spatial_pointact_unfrozen_vlm",
]  # fmt: skip


def test_unknown_experiment_suggests_nearest_names():
    with pytest.raises(ValueError, match=r"did you mean 'libero_spatial_pointact'"):
        get_config("libero_spatal_pointact")
    with pytest.raises(ValueError, match=r"did you mean 'metaworld_demo'"):
        get_config("metaworld-demo")


def test_unknown_field_suggests_nearest_fields():
    cfg = get_config("metaworld_demo")
    with pytest.raises(ValueError, match=r"did you mean --optim\.lr"):
        apply_overrides(cfg, {"optim.lrr": "1"})
    with pytest.raises(ValueError, match=r"did you mean --steps"):
        apply_overrides(cfg, ["--stpes=3"])
    with pytest.raises(ValueError, match=r"--policy\.vlm\.image_size"):
        apply_overrides(cfg, ["--policy.vlm.image_sise=28"])
    with pytest.raises(ValueError, match=r"did you mean --optim\.lr"):  # leaf name alone
        apply_overrides(cfg, ["--lr=1e-3"])


def test_overrides_are_typed_and_revalidated():
    cfg = get_config(
        "metaworld_demo",
        ["--optim.lr=1.234e-4", "--steps", "2e3", "--optim.betas=0.8,0.9", "--mixed_precision", "bf16",
         "--policy.vlm.model_path=/models/qwen", "--data.episodes=[0,2]", "--gradient_checkpointing"],
    )  # fmt: skip
    assert cfg.optim.lr == 1.234e-4 and cfg.steps == 2000 and cfg.optim.betas == (0.8, 0.9)
    assert cfg.mixed_precision == "bf16" and cfg.gradient_checkpointing is True
    assert cfg.policy.vlm.model_path == "/models/qwen" and cfg.data.episodes == (0, 2)
    assert get_config("metaworld_demo").optim.lr != 1.234e-4  # the registry hands out fresh configs
    with pytest.raises(ValueError, match=r"mixed_precision must be one of \['bf16', 'no'\]"):
        apply_overrides(cfg, ["--mixed_precision=fp16"])
    with pytest.raises(ValueError, match=r"optim\.lr must be > 0"):
        apply_overrides(cfg, ["--optim.lr=-1"])
    h = cfg.policy.chunk_size + 1  # metaworld_demo's own H is the demo engineer's to tune
    assert cfg.data.chunk_size is None  # one source: the data side takes H from the policy
    one = apply_overrides(cfg, [f"--policy.chunk_size={h}"])
    assert one.policy.chunk_size == one.data.resolve(one.policy).chunk_size == h
    with pytest.raises(ValueError, match=rf"policy.chunk_size \({h}\) differs from data.chunk_size \({h + 1}\)"):
        apply_overrides(cfg, [f"--policy.chunk_size={h}", f"--data.chunk_size={h + 1}"])
    with pytest.raises(ValueError, match=rf"data.chunk_size \({h + 1}\) differs from policy.chunk_size \({h}\)"):
        one.data.__class__(chunk_size=h + 1).resolve(one.policy)
    with pytest.raises(ValueError, match="must be an integer"):
        apply_overrides(cfg, ["--steps=1.5"])


def test_parse_override_args():
    assert parse_override_args(["--a.b=1", "--c", "2", "--flag", "--d-e=x"]) == {
        "a.b": "1", "c": "2", "flag": "true", "d_e": "x"
    }
    with pytest.raises(ValueError, match="must look like"):
        parse_override_args(["steps=3"])


def test_train_config_validation_messages_say_how_to_fix():
    with pytest.raises(ValueError, match="--global_batch_size / --grad_accum_steps"):
        TrainConfig(global_batch_size=10, grad_accum_steps=4)
    with pytest.raises(ValueError, match="steps must be an integer >= 1"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match="multiple of 8"):
        TrainConfig(global_batch_size=12, grad_accum_steps=2).per_process_batch_size(4)
    assert TrainConfig(global_batch_size=128).per_process_batch_size(2) == 64


def test_paper_recipes():
    assert set(PAPER) | {"metaworld_demo"} <= set(EXPERIMENTS)
    for name in PAPER:
        cfg = get_config(name)
        assert cfg.global_batch_size == 128 and cfg.optim.lr == 5e-5 and cfg.schedule.decay == "cosine"
        assert 20_000 <= cfg.steps <= 50_000 and cfg.mixed_precision == "bf16"
        assert cfg.policy.point_cloud.max_points == 4096 and cfg.policy.point_cloud.voxel_size_m == 0.01
        data = cfg.data.resolve(cfg.policy)  # H, cloud, use_points and image size come from the policy
        assert data.image_size == 256 and len(data.vlm_cameras) == 1
        assert data.point_cloud == cfg.policy.point_cloud and data.use_points == cfg.policy.uses_points
        json.loads(cfg.to_json())  # serialisable
    lib = get_config("libero_spatial_pointact").policy
    assert (lib.head, lib.chunk_size, lib.n_action_steps) == ("regression", 16, 8)
    assert lib.ptv3.enc_channels == (64, 128, 256, 512, 768) and lib.ptv3.enc_depths == (3, 3, 3, 12, 3)
    rl = get_config("rlbench10_pointact")
    assert (rl.policy.head, rl.policy.chunk_size, rl.data.resolve(rl.policy).chunk_size) == ("classification", 1, 1)
    assert get_config("libero_spatial_gr00t_multiscale_128").policy.multiscale_k == 128
    assert get_config("libero_spatial_gr00t_point").policy.use_points == "last_stage"
    assert get_config("libero_spatial_pointact_no_image").policy.vlm.use_images is False
    assert get_config("libero_spatial_pointact_unfrozen_vlm").policy.vlm.freeze is False
    assert get_config("libero_spatial_pointact").policy.vlm.freeze is True


def test_lr_schedule_warmup_then_cosine():
    optim, sched = OptimConfig(lr=1.0), ScheduleConfig(warmup_steps=4, min_lr_ratio=0.1)
    lrs = [lr_at(s, optim, sched, 14) for s in range(14)]
    assert lrs[:4] == [0.25, 0.5, 0.75, 1.0]
    assert lrs[4] == pytest.approx(1.0)
    assert lrs[9] == pytest.approx(0.1 + 0.45 * (1 + math.cos(math.pi * 0.5)))
    assert all(a >= b for a, b in itertools.pairwise(lrs[4:])) and lrs[-1] > 0.1
    assert lr_at(14, optim, sched, 14) == pytest.approx(0.1)
    assert lr_at(7, optim, ScheduleConfig(warmup_steps=0, decay="constant"), 14) == 1.0


def test_fingerprint_ignores_run_length_and_logging_only():
    a = get_config("metaworld_demo").to_dict()
    b = apply_overrides(get_config("metaworld_demo"), ["--steps=5000", "--log_every=7", "--output_dir=/x"]).to_dict()
    assert diff_dicts(config_fingerprint(a), config_fingerprint(b)) == []
    c = apply_overrides(get_config("metaworld_demo"), ["--optim.lr=0.0123"]).to_dict()
    assert diff_dicts(config_fingerprint(a), config_fingerprint(c)) == [f"optim.lr: {a['optim']['lr']!r} != 0.0123"]
    # the frame cache serves identical samples: a run resumes (and the demo reuses it) whatever its size
    d = apply_overrides(get_config("metaworld_demo"), ["--data.frame_cache_mb=0"]).to_dict()
    assert d["data"]["frame_cache_mb"] == 0 and diff_dicts(config_fingerprint(a), config_fingerprint(d)) == []
    from pointact.train.config import result_fields

    assert result_fields(a) == result_fields(d) and result_fields(a) != result_fields(c)


def test_the_demo_experiment_keeps_its_vlm_cache_with_the_run(tmp_path):
    """A run on other data does not write into the demo's folder: the default cache is ``<run_dir>/vlm_cache``."""
    from pathlib import Path

    cfg = get_config("metaworld_demo", [f"--output_dir={tmp_path / 'run'}"])
    assert cfg.vlm_cache_dir == "{run_dir}/vlm_cache" and cfg.vlm_cache_path == tmp_path / "run" / "vlm_cache"
    assert get_config("metaworld_demo").vlm_cache_path == Path("outputs/metaworld_demo/vlm_cache")
    shared = get_config("metaworld_demo", [f"--vlm_cache_dir={tmp_path / 'shared'}"])
    assert shared.vlm_cache_path == tmp_path / "shared"  # a shared cache is fine: it is keyed by backbone + frame
    assert get_config("metaworld_demo", ["--vlm_cache_dir="]).vlm_cache_path is None
