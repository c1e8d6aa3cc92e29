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


def test_on_the_libero_recipe_every_method_trains_the_vlm_as_pointact_does():
    """The LIBERO demo trains its tiny VLM with the expert (a random one gives the instruction nothing to read):
    every baseline gets that same VLM, trained, and so none reads a feature cache."""
    from pointact.cli.bench import METHODS, method_config
    from pointact.eval.demo import demo_train_config

    base = demo_train_config(Path("outputs/x"), Path("outputs/x/episodes"), "libero_spatial_demo")
    assert base.policy.vlm.freeze is False and not base.vlm_cache_dir
    for m in METHODS:
        cfg = method_config(base, m)
        assert cfg.name == ("libero_spatial_demo" if m == "pointact" else f"libero_spatial_demo_{m}")
        assert cfg.policy.vlm == base.policy.vlm and not cfg.vlm_cache_dir, m
        assert (cfg.steps, cfg.global_batch_size, cfg.data, cfg.optim) == (base.steps, base.global_batch_size,
                                                                          base.data, base.optim), m
        assert (cfg.policy.state_dim, cfg.policy.action_dim, cfg.policy.n_action_steps) == (8, 7, 8), m


def test_a_libero_demo_run_gives_its_suite_and_recipe(tmp_path):
    import json

    from pointact.cli.bench import _demo_experiment, _finished_demo

    (tmp_path / "collect_summary.json").write_text(json.dumps(
        {"request": {"benchmark": "libero", "suite": "libero_object", "tasks": ["0", "3"]}}))
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "results.json").write_text(json.dumps(
        {"tasks": {}, "demo_stamp": {"benchmark": "libero", "episodes": 10, "max_steps": 280}}))
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "train_config.json").write_text(json.dumps({"name": "libero_object_demo"}))
    demo = _finished_demo(tmp_path)
    assert (demo["env"], demo["suite"], demo["experiment"], demo["tasks"]) == (
        "libero", "libero_object", "libero_object_demo", ["0", "3"])
    assert _demo_experiment(demo, None) == "libero_object_demo"  # the demo's recipe
    assert _demo_experiment(demo, "libero_object_demo_keyframe") == "libero_object_demo_keyframe"  # as asked
    assert _demo_experiment(None, None) == "metaworld_demo"
    with pytest.raises(ValueError, match=r"pointact demo --env libero"):
        _demo_experiment(None, "libero_object_demo")  # LIBERO's recipe on Meta-World's store: refused


def test_the_pointact_row_reuses_the_demo_run_only_under_the_demos_config(tmp_path):
    """``bench ablation --demo`` and ``bench seeds --demo`` take the demo's evaluation for a run whose config is
    the demo's (paths aside); ``--set`` or ``--steps`` make it another run, trained and evaluated anew."""
    import json

    from pointact.cli.bench import _reusable_demo_run, method_config
    from pointact.eval.demo import demo_train_config

    demo_dir = tmp_path / "demo"
    trained = demo_train_config(demo_dir, demo_dir / "episodes", "libero_object_demo")
    results = {"tasks": {}, "mean_success": 0.5, "demo_stamp": {"tasks": ["0", "1"], "episodes": 10, "max_steps": 280}}
    demo = {"dir": demo_dir, "results": results, "train_config": json.loads(json.dumps(trained.to_dict()))}

    def row(overrides=(), steps=None, method="pointact", episodes=10):
        base = demo_train_config(tmp_path / "ablation" / method, demo_dir / "episodes", "libero_object_demo",
                                 list(overrides), steps)
        return _reusable_demo_run(demo, method_config(base, method), ["0", "1"], episodes, 280)

    assert row() is results  # the ablation's PointACT config under its own output directory: the demo's run
    assert row(["seed=1"]) is None and row(["optim.lr=2e-4"]) is None and row(steps=7) is None
    assert row(method="gr00t") is None and row(episodes=5) is None  # another policy, another protocol
    assert _reusable_demo_run(demo, trained, ["0"], 10, 280) is None  # another task list
