"""``pointact demo --env libero``: its settings, and (slow) the whole pipeline at toy size through the real
entry point: the scripted LIBERO expert, a few training steps, the standard init states, table, chart, video;
a re-run reuses every stage, and an interrupted collection or evaluation resumes."""

from __future__ import annotations

import json

import pytest

from tests.cli.conftest import explain, run_cli

#: ``pointact demo --env libero`` at toy size: 1 Object task, 2 expert episodes, 4 training steps of batch 4,
#: 2 standard init states with a 24-step limit, one video.
TINY_LIBERO_DEMO = [
    "demo", "--env", "libero", "--suite", "object", "--tasks", "0", "--episodes", "2", "--steps", "4",
    "--eval-episodes", "2", "--eval-max-steps", "24", "--workers", "1", "--videos", "1", "--no-progress",
    "--set", "global_batch_size=4", "--set", "num_workers=0", "--set", "schedule.warmup_steps=1", "--set", "log_every=1",
    "--set", "logger=none",
]  # fmt: skip


def test_libero_demo_config_picks_the_suites_defaults_and_refuses_what_it_cannot_run():
    import argparse

    from pointact.cli.demo import add_arguments
    from pointact.config_io import from_dict, to_dict
    from pointact.eval.demo import DemoConfig, _observation_stride
    from pointact.train.experiments import LIBERO_DEMO_SPATIAL_TASKS, get_config

    spatial = DemoConfig(env="libero")
    assert (str(spatial.out_dir), spatial.experiment_name) == ("outputs/demo_libero_spatial", "libero_spatial_demo")
    assert (spatial.episodes_per_task, spatial.eval_episodes_per_task, spatial.eval_step_limit) == (20, 10, 220)
    obj = DemoConfig(env="libero", suite="libero_object", eval_max_steps=30)
    assert (obj.suite, obj.experiment_name, obj.eval_step_limit) == ("object", "libero_object_demo", 30)
    assert from_dict(DemoConfig, to_dict(obj)) == obj
    assert DemoConfig().eval_step_limit == 250 and DemoConfig().episodes_per_task == 25  # Meta-World's, as before
    assert 4 not in LIBERO_DEMO_SPATIAL_TASKS and 9 not in LIBERO_DEMO_SPATIAL_TASKS  # the expert cannot do them
    keyframe = DemoConfig(env="libero", suite="object", head="classification")
    assert (str(keyframe.out_dir), keyframe.experiment_name) == ("outputs/demo_libero_object_keyframe",
                                                                 "libero_object_demo_keyframe")
    for bad, message in [({"suite": "goal"}, "runs the suites"),
                         ({"tasks": ("pick-place",)}, "task indices"), ({"eval_episodes": 51}, "50 init states"),
                         ({"episodes": 0}, "must be >= 1")]:
        with pytest.raises(ValueError, match=message):
            DemoConfig(env="libero", **bad)
    # the experiments read what the demo records and the evaluation renders: one 128 px agentview camera
    for suite in ("spatial", "object"):
        cfg = get_config(f"libero_{suite}_demo")
        assert cfg.policy.point_cloud.cameras == ("agentview",) and cfg.data.vlm_cameras == ("agentview",)
        assert (cfg.policy.chunk_size, cfg.policy.n_action_steps, cfg.policy.state_dim, cfg.policy.action_dim) == (
            16, 8, 8, 7)
        assert cfg.policy.vlm.model_path == "tiny" and cfg.data.root == f"outputs/demo_libero_{suite}/episodes"
        # the keyframe twin: the same model, cloud and camera with the classification head on next-keyframe poses
        kf = get_config(f"libero_{suite}_demo_keyframe")
        assert (kf.policy.head, kf.policy.chunk_size, kf.policy.action_dim, kf.steps) == ("classification", 1, 7,
                                                                                          cfg.steps)
        assert kf.policy.point_cloud == cfg.policy.point_cloud and kf.policy.vlm == cfg.policy.vlm
        assert (kf.data.keyframes_from, kf.data.keyframe_target) == ("keyframe", "extra/keyframe_pose")
        # both heads collect one store: the regression recipe's stride, the keyframes rendered at any stride
        for head, recipe in (("regression", cfg), ("classification", kf)):
            assert _observation_stride(DemoConfig(env="libero", suite=suite, head=head), recipe) == 8
        assert _observation_stride(DemoConfig(env="libero", suite=suite, head="classification",
                                              observation_stride=1), kf) == 1
    assert _observation_stride(DemoConfig(), get_config("metaworld_demo")) == 1  # Meta-World renders every step
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--env", "libero", "--suite", "object", "--tasks", "0,3"])
    assert (args.env, args.suite, args.tasks, args.episodes, args.eval_max_steps) == ("libero", "object", ["0", "3"],
                                                                                       None, None)


def test_libero_demo_bad_option_is_one_line_exit_2(tmp_path):
    proc = run_cli("demo", "--env", "libero", "--tasks", "bowl", "--out", tmp_path, timeout=120)
    assert proc.returncode == 2, explain(proc)
    assert "task indices of the suite" in proc.stderr and "Traceback" not in proc.stderr, explain(proc)


@pytest.mark.slow
@pytest.mark.sim
def test_libero_demo_end_to_end_at_toy_size_then_a_rerun_reuses_every_stage(tmp_path):
    pytest.importorskip("libero.libero", reason="needs the libero extra: pip install 'pointact[libero]'")
    from pointact.data.store import EpisodeStore

    out = tmp_path / "demo"
    proc = run_cli(*TINY_LIBERO_DEMO, "--out", out, timeout=1500)
    assert proc.returncode == 0, explain(proc)
    assert "PointACT demo on LIBERO-Object (1 tasks, the first 2 standard init states each, 24-step limit)" in proc.stdout
    assert "pick_up_the_alphabet_soup_and_place_it_in_the_basket" in proc.stdout, explain(proc)

    store = EpisodeStore(out / "episodes")
    assert store.num_episodes == 2
    frame = store.get_frame(0)
    assert set(frame["images"]) == {"agentview"} and frame["images"]["agentview"].shape == (128, 128, 3)
    assert json.loads(store.infos[0])["source"].startswith("sampled/libero_object/0/")

    results = json.loads((out / "eval/results.json").read_text())
    assert results["env"]["benchmark"] == "libero" and results["suite"] == "libero_object"
    assert results["protocol"]["max_steps"] == 24 and results["protocol"]["num_wait_steps"] == 10
    assert [(e["task_id"], e["init_state_id"]) for e in results["episodes"]] == [(0, 0), (0, 1)]
    assert all(1 <= e["steps"] <= 24 for e in results["episodes"])
    assert (out / "eval/success.png").is_file() and results["chart"].endswith("success.png")
    assert len(list((out / "eval/videos").glob("*.mp4"))) == 1
    assert (out / "train/checkpoints/last/model.safetensors").is_file()
    timings = json.loads((out / "demo_timings.json").read_text())
    assert all(timings[k] > 0 for k in ("collect_s", "train_s", "eval_s", "total_s"))

    weights = out / "train/checkpoints/last/model.safetensors"
    stamp = weights.stat().st_mtime_ns
    again = run_cli(*TINY_LIBERO_DEMO, "--out", out, timeout=600)
    assert again.returncode == 0, explain(again)
    for stage in ("reusing 2 collected episodes", "reusing the finished training run", "reusing evaluation results"):
        assert stage in again.stderr, explain(again)
    assert weights.stat().st_mtime_ns == stamp

    # interrupted after collecting and in the middle of evaluating: the same request resumes both
    (out / "collect_summary.json").unlink()
    (out / "eval/results.json").unlink()
    resumed = run_cli(*TINY_LIBERO_DEMO, "--out", out, timeout=600)
    assert resumed.returncode == 0, explain(resumed)
    for stage in ("resuming the interrupted collection", "collected 0 new episodes", "reusing the finished training run",
                  "0 episodes to run, 2 already in"):
        assert stage in resumed.stderr, explain(resumed)
    assert EpisodeStore(out / "episodes").num_episodes == 2 and weights.stat().st_mtime_ns == stamp
    assert json.loads((out / "eval/results.json").read_text())["episodes"] == results["episodes"]


@pytest.mark.slow
@pytest.mark.sim
def test_libero_keyframe_demo_end_to_end_at_toy_size(tmp_path):
    """``--head classification`` on LIBERO: the collector's keyframes, the classification head, keyframe
    control through the LIBERO executor, a video with the predicted target drawn."""
    pytest.importorskip("libero.libero", reason="needs the libero extra: pip install 'pointact[libero]'")
    out = tmp_path / "demo"
    proc = run_cli(*TINY_LIBERO_DEMO, "--head", "classification", "--out", out, timeout=1500)
    assert proc.returncode == 0, explain(proc)
    assert "PointACT demo on LIBERO-Object, classification head (1 tasks" in proc.stdout, explain(proc)
    # the regression demo's stride: one store serves both heads
    assert json.loads((out / "collect_request.json").read_text())["observation_stride"] == 8
    results = json.loads((out / "eval/results.json").read_text())
    assert results["label"] == "pointact-keyframe" and results["suite"] == "libero_object"
    assert all(e["keyframes"] >= 1 and len(e["targets"]) == e["keyframes"] for e in results["episodes"])
    assert len(list((out / "eval/videos").glob("*.mp4"))) == 1
    cfg = json.loads((out / "train/train_config.json").read_text())
    assert cfg["policy"]["head"] == "classification" and cfg["name"] == "libero_object_demo_keyframe"


@pytest.mark.slow
@pytest.mark.sim
def test_bench_seeds_and_ablation_on_a_libero_demo_run(tmp_path):
    """``pointact bench seeds --demo DIR`` and ``bench ablation --demo DIR`` on a LIBERO demo run: the demo
    is seed 0 and the PointACT row, the others train on its store with its recipe and are evaluated on the same
    standard init states."""
    pytest.importorskip("libero.libero", reason="needs the libero extra: pip install 'pointact[libero]'")
    out = tmp_path / "demo"
    proc = run_cli(*TINY_LIBERO_DEMO, "--out", out, timeout=1500)
    assert proc.returncode == 0, explain(proc)
    demo = json.loads((out / "eval/results.json").read_text())
    sets = [a for i, a in enumerate(TINY_LIBERO_DEMO) if a == "--set" or TINY_LIBERO_DEMO[i - 1] == "--set"]

    seeds = tmp_path / "seeds"
    proc = run_cli("bench", "seeds", "--demo", out, "--seeds", "2", "--steps", "4", "--workers", "1", "--no-progress",
                   "--out", seeds, *sets, timeout=900)
    assert proc.returncode == 0, explain(proc)
    assert "seed 0: the demo run" in proc.stderr, explain(proc)  # the demo's recipe, not Meta-World's
    saved = json.loads((seeds / "seed_1/train/train_config.json").read_text())
    assert (saved["name"], saved["seed"], saved["data"]["seed"], saved["vlm_cache_dir"]) == (
        "libero_object_demo", 1, 1, "")  # it trains its VLM: no feature cache
    seed_1 = json.loads((seeds / "seed_1/eval/results.json").read_text())
    assert [(e["task_id"], e["init_state_id"]) for e in seed_1["episodes"]] == [
        (e["task_id"], e["init_state_id"]) for e in demo["episodes"]]  # the same standard init states
    report = json.loads((seeds / "seeds.json").read_text())
    assert report["experiment"] == "libero_object_demo" and report["summary"]["seeds"] == [0, 1]
    assert list(report["summary"]["tasks"]) == list(demo["tasks"]) and (seeds / "seeds.png").is_file()

    ablation = tmp_path / "ablation"
    proc = run_cli("bench", "ablation", "--demo", out, "--methods", "pointact,gr00t,eo1", "--steps", "4", "--workers",
                   "1", "--no-progress", "--out", ablation, *sets, timeout=900)
    assert proc.returncode == 0, explain(proc)
    table = json.loads((ablation / "ablation.json").read_text())
    assert table["benchmark"] == "LIBERO-Object" and list(table["results"]) == ["pointact", "gr00t", "eo1"]
    assert table["results"]["pointact"]["mean"]["rate"] == demo["mean_success"]  # the demo's own evaluation
    for method in ("gr00t", "eo1"):
        cfg = json.loads((ablation / method / "train/train_config.json").read_text())
        assert cfg["name"] == f"libero_object_demo_{method}" and cfg["policy"]["policy_type"] == method
        assert cfg["global_batch_size"] == 4 and cfg["policy"]["vlm"]["freeze"] is False  # the demo's budget
        res = json.loads((ablation / method / "eval/results.json").read_text())
        assert res["suite"] == "libero_object" and len(res["episodes"]) == len(demo["episodes"])
    assert (ablation / "ablation.png").is_file()
    head = next(line for line in proc.stdout.splitlines() if line.startswith("method"))
    assert head.split()[:3] == ["method", "00", "mean"], explain(proc)  # LIBERO's columns: the task index
