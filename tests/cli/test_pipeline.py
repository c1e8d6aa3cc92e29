"""``demo``, ``train``, ``eval``, ``serve`` and ``inspect`` through the real entry point on Meta-World data of
CI size: one tiny demo run, whose store, VLM feature cache and checkpoint the other commands use."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from tests.cli.conftest import TINY_DEMO, cli_argv, cli_env, explain, run_cli
from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.sim

#: `pointact train metaworld_demo` at toy size on the demo's store
TRAIN = ["--global_batch_size=4", "--num_workers=0", "--schedule.warmup_steps=1", "--log_every=1", "--logger=none",
         "--cpu"]  # fmt: skip


def test_demo_runs_every_stage_and_a_rerun_reuses_them(demo_dir):
    results = json.loads((demo_dir / "eval/results.json").read_text())
    reach = results["tasks"]["reach"]
    assert reach["trials"] == 1 and reach["steps_per_episode"] == [4] and reach["seeds"][0] >= 1_000_000
    assert (demo_dir / "train/checkpoints/last/model.safetensors").is_file()
    assert any((demo_dir / "vlm_cache").rglob("*")), "the demo trained without filling the VLM feature cache"
    timings = json.loads((demo_dir / "demo_timings.json").read_text())
    assert timings["train_s"] > 0
    weights = demo_dir / "train/checkpoints/last/model.safetensors"
    stamp = weights.stat().st_mtime_ns
    again = run_cli(*TINY_DEMO, "--out", demo_dir)
    assert again.returncode == 0, explain(again)
    for stage in ("reusing 1 collected episodes", "reusing the finished training run", "reusing evaluation results"):
        assert stage in again.stderr, explain(again)
    assert weights.stat().st_mtime_ns == stamp


def test_train_with_the_vlm_feature_cache_then_bad_usage(demo_dir, tmp_path):
    """The demo's training path: frozen tiny VLM, features read from the (warm) cache the demo filled."""
    cache = demo_dir / "vlm_cache"
    before = sorted(p.name for p in cache.rglob("*") if p.is_file())
    proc = run_cli("train", "metaworld_demo", f"--data.root={demo_dir / 'episodes'}", f"--vlm_cache_dir={cache}",
                   f"--output_dir={tmp_path / 'run'}", "--steps=2", *TRAIN)
    assert proc.returncode == 0, explain(proc)
    assert (tmp_path / "run/checkpoints/last").resolve().name == "step_00000002"
    lines = [json.loads(x) for x in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert np.isfinite([x["train/loss"] for x in lines if "train/loss" in x]).all()
    assert sorted(p.name for p in cache.rglob("*") if p.is_file()) == before, "a warm cache gained entries"
    # bad usage: exit 2 with the hint, nothing written
    proc = run_cli("train", "metaworld_dmo")
    assert proc.returncode == 2 and "did you mean 'metaworld_demo'" in proc.stderr, explain(proc)
    proc = run_cli("train", "metaworld_demo", "--optim.lrr=3")
    assert proc.returncode == 2 and "did you mean --optim.lr" in proc.stderr, explain(proc)
    proc = run_cli("train")
    assert proc.returncode == 2 and "give an experiment name" in proc.stderr, explain(proc)


def test_train_exits_143_on_sigterm_with_a_checkpoint_and_resumes(demo_dir, tmp_path):
    run = tmp_path / "run"
    argv = cli_argv("train", "metaworld_demo", f"--data.root={demo_dir / 'episodes'}",
                    f"--vlm_cache_dir={demo_dir / 'vlm_cache'}", f"--output_dir={run}", "--steps=100000",
                    "--ckpt_every=100000", *TRAIN)
    proc = subprocess.Popen(argv, env=cli_env(), cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        deadline = time.monotonic() + 240
        metrics = run / "metrics.jsonl"
        while proc.poll() is None and time.monotonic() < deadline and not (metrics.exists() and metrics.read_text()):
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, out[-3000:]
    step = json.loads((run / "checkpoints/last/training_state/state.json").read_text())["step"]
    assert 1 <= step < 100000
    resumed = run_cli("train", "metaworld_demo", "--resume", f"--data.root={demo_dir / 'episodes'}",
                      f"--vlm_cache_dir={demo_dir / 'vlm_cache'}", f"--output_dir={run}", f"--steps={step + 1}",
                      "--ckpt_every=100000", *TRAIN)
    assert resumed.returncode == 0, explain(resumed)
    assert (run / "checkpoints/last").resolve().name == f"step_{step + 1:08d}"


def test_eval_writes_results_and_refuses_bad_usage(demo_dir, tmp_path):
    ckpt = demo_dir / "train/checkpoints/last"
    proc = run_cli("eval", ckpt, "--env", "metaworld", "--tasks", "reach", "--episodes", "1", "--max-steps", "3",
                   "--videos", "0", "--batch-envs", "1", "--no-progress", "--out", tmp_path / "eval")
    assert proc.returncode == 0, explain(proc)
    results = json.loads((tmp_path / "eval/results.json").read_text())
    assert results["tasks"]["reach"]["trials"] == 1 and results["tasks"]["reach"]["steps_per_episode"] == [3]
    assert "results:" in proc.stdout
    assert results["env"]["tasks"] == ["reach"] and results["protocol"]["parallel_envs"] == 1
    proc = run_cli("eval", ckpt, "--env", "gazebo")
    assert proc.returncode == 2 and "unknown environment 'gazebo'" in proc.stderr, explain(proc)
    assert "registered: ['libero', 'metaworld', 'rlbench', 'so101']" in proc.stderr, explain(proc)  # the built-ins register
    proc = run_cli("eval", ckpt, "--env", "libero", "--sensor-noise", "1")
    assert proc.returncode == 2 and "--env metaworld only" in proc.stderr, explain(proc)
    proc = run_cli("eval")
    assert proc.returncode == 2 and "checkpoint" in proc.stderr, explain(proc)


def test_serve_answers_health_metadata_and_inference_then_stops_on_sigterm(demo_dir, tmp_path):
    from pointact.client import WebsocketClientPolicy
    from pointact.envs.metaworld import MetaWorldEnv
    from pointact.eval.demo import demo_env_config, recording_cameras
    from pointact.policy import load_policy
    from pointact.train.experiments import get_config

    ckpt = demo_dir / "train/checkpoints/last"
    cfg = load_policy(ckpt).config
    env = MetaWorldEnv(dataclasses.replace(demo_env_config(recording_cameras(get_config("metaworld_demo"))), task="reach"))
    try:
        obs, _ = env.reset(seed=3)  # a real observation of the demo's cameras
    finally:
        env.close()
    ready = tmp_path / "ready.json"
    proc = subprocess.Popen(cli_argv("serve", ckpt, "--port", "0", "--threads", "1", "--ready-file", ready),
                            env=cli_env(), cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert ready.exists(), proc.communicate(timeout=10)[0][-3000:]
        port = json.loads(ready.read_text())["port"]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
            assert r.status == 200
        with WebsocketClientPolicy("127.0.0.1", port, wait_timeout_s=10) as client:
            meta = client.get_server_metadata()
            assert (meta["action_dim"], meta["chunk_size"]) == (cfg.action_dim, cfg.chunk_size)
            reply = client.infer(obs, timeout_s=60)
            assert reply["actions"].shape == (cfg.chunk_size, cfg.action_dim)
            assert np.isfinite(reply["actions"]).all()
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=30)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out[-3000:]  # SIGTERM: a clean stop
    bad = run_cli("serve", ckpt, "--port", "eighty")
    assert bad.returncode == 2 and "invalid int value" in bad.stderr, explain(bad)


def test_inspect_summarises_and_renders_and_refuses_a_missing_store(demo_dir, tmp_path):
    proc = run_cli("inspect", demo_dir / "episodes", "--json", "--out", tmp_path / "renders", "--frames", "2")
    assert proc.returncode == 0, explain(proc)
    summary = json.loads(proc.stdout[: proc.stdout.rindex("}") + 1])
    assert summary["num_episodes"] == 1
    pngs = sorted(Path(tmp_path / "renders").glob("*.png"))
    assert len(pngs) == 2 and all(p.stat().st_size > 1000 for p in pngs)
    proc = run_cli("inspect", tmp_path / "no_such_store")
    assert proc.returncode == 1 and "no_such_store" in proc.stderr, explain(proc)
    proc = run_cli("inspect")
    assert proc.returncode == 2, explain(proc)
