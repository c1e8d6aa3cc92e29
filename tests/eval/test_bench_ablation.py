"""``pointact bench ablation`` gives every method the demo's budget, changing only the policy."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest


def test_methods_share_the_budget_and_differ_only_in_the_policy():
    from pointact.cli.bench import METHODS, method_config
    from pointact.eval.demo import demo_train_config

    base = demo_train_config(Path("outputs/x"), Path("outputs/x/episodes"))
    cfgs = {m: method_config(base, m) for m in METHODS}
    for m, cfg in cfgs.items():
        assert (cfg.steps, cfg.global_batch_size, cfg.optim, cfg.schedule) == (
            base.steps, base.global_batch_size, base.optim, base.schedule), m
        assert cfg.policy.chunk_size == base.policy.chunk_size and cfg.policy.point_cloud == base.policy.point_cloud
        # the same VLM for all; the monolithic EO1 rows fine-tune its LLM (no frozen-feature cache)
        frozen = m not in ("eo1", "eo1_point")
        assert cfg.policy.vlm == dataclasses.replace(base.policy.vlm, freeze=frozen), m
        assert bool(cfg.vlm_cache_dir) == frozen and cfg.policy.feat_norm == base.policy.feat_norm
        assert cfg.data.resolve(cfg.policy).use_points == cfg.policy.uses_points
    assert cfgs["pointact"].policy.policy_type == "pointact"
    assert cfgs["gr00t"].policy.policy_type == "gr00t" and not cfgs["gr00t"].policy.uses_points
    assert cfgs["gr00t_point"].policy.use_points == "last_stage"
    assert cfgs["eo1"].policy.policy_type == "eo1" and not cfgs["eo1"].policy.uses_points
    assert cfgs["eo1_point"].policy.use_points and cfgs["eo1_point"].policy.ptv3.in_channels == 9
    with pytest.raises(ValueError, match="unknown method"):
        method_config(base, "eo2")


def test_reusing_a_demo_run_reads_its_protocol_and_names_what_is_missing(tmp_path):
    import json

    from pointact.cli.bench import _finished_demo

    with pytest.raises(FileNotFoundError, match=r"collect_summary\.json is missing"):
        _finished_demo(tmp_path)
    (tmp_path / "collect_summary.json").write_text(json.dumps({"request": {"tasks": ["push", "reach"]}}))
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "results.json").write_text(json.dumps({"tasks": {}}))
    with pytest.raises(ValueError, match="no demo_stamp"):
        _finished_demo(tmp_path)
    results = {"tasks": {}, "demo_stamp": {"episodes": 7, "max_steps": 123}}
    (tmp_path / "eval" / "results.json").write_text(json.dumps(results))
    (tmp_path / "demo_timings.json").write_text(json.dumps({"train_s": 10.0, "eval_s": 5.0}))
    demo = _finished_demo(tmp_path)
    assert (demo["tasks"], demo["eval_episodes"], demo["eval_max_steps"], demo["train_eval_s"]) == (
        ["push", "reach"], 7, 123, 15.0)
