"""Served = evaluated on LIBERO: one checkpoint, the same standard init states, through ``pointact eval --env
libero`` (a subprocess) and through a real ``pointact serve`` process + ``examples/libero_client.py`` (the
``pointact-client`` package, cameras rendered only when it asks for a chunk); per episode the same success
and the same length, and one request per ``n_action_steps`` steps.

Default suite: an untrained checkpoint of the ``libero_object_demo`` model on 2 init states. Slow: a
checkpoint trained for a few steps on two scripted Object episodes, on 10 init states.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.cli.conftest import cli_argv, cli_env
from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.sim
pytest.importorskip("libero.libero", reason="needs the libero extra: pip install 'pointact[libero]'")


def _untrained_checkpoint(directory: Path) -> Path:
    """The ``libero_object_demo`` policy with its initial weights and made-up normalisation, saved as training
    saves a checkpoint (weights, config, processor)."""
    import torch

    from pointact.data.processor import build_processor, write_processor
    from pointact.envs.libero.importer import libero_store_metadata
    from pointact.policy import make_policy
    from pointact.policy.normalize import compute_norm_stats
    from pointact.train.experiments import get_config

    cfg = get_config("libero_object_demo")
    torch.manual_seed(0)
    policy = make_policy(cfg.policy).eval()
    rng = np.random.default_rng(0)
    policy.set_norm_stats({"state": compute_norm_stats(rng.normal(0.0, 0.3, (64, 8))),
                           "action": compute_norm_stats(rng.normal(0.0, 0.5, (64, 7)))})
    policy.save_pretrained(directory)
    meta = libero_store_metadata(("agentview",), 128, source="libero-scripted-experts")  # what collect records
    write_processor(directory, build_processor(policy.config, cfg.data, meta))
    return directory


def _eval(checkpoint: Path, out: Path, episodes: int, max_steps: int) -> dict:
    argv = cli_argv("eval", checkpoint, "--env", "libero", "--tasks", "object:0", "--episodes", episodes,
                    "--max-steps", max_steps, "--videos", "0", "--out", out, "--no-progress")
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=1200, env=cli_env(), cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "results.json").read_text())


def _served(checkpoint: Path, episodes: int, max_steps: int) -> tuple[list[dict], int]:
    from libero_client import run_served_episodes

    from pointact.client import WebsocketClientPolicy
    from pointact.serve.process import ServerProcess, python_module_argv

    argv = python_module_argv("pointact.cli.main", "serve", str(checkpoint), "--port", "0", "--threads", "1")
    with ServerProcess(argv, ready_timeout_s=300, env=cli_env(), cwd=REPO_ROOT) as srv, WebsocketClientPolicy(
        "127.0.0.1", srv.port, wait_timeout_s=60
    ) as client:
        every = int(client.get_server_metadata()["n_action_steps"])
        return run_served_episodes(client, "object", 0, list(range(episodes)), max_steps=max_steps), every


def _check_served_equals_eval(checkpoint: Path, out: Path, episodes: int, max_steps: int) -> list[dict]:
    from libero_client import compare_with_eval

    evaluated = _eval(checkpoint, out / "eval", episodes, max_steps)
    assert evaluated["protocol"]["max_steps"] == max_steps and evaluated["protocol"]["num_wait_steps"] == 10
    served, every = _served(checkpoint, episodes, max_steps)
    rows = compare_with_eval(served, evaluated)
    assert [(r["task_id"], r["init_state_id"]) for r in rows] == [(0, i) for i in range(episodes)]
    different = [r for r in rows if not r["same"]]
    assert not different, f"served != evaluated on {len(different)}/{len(rows)} init states: {different}"
    for s in served:  # a chunk at the first step and then every n_action_steps steps
        assert s["requests"] == math.ceil(s["steps"] / every), s
    return rows


def test_untrained_checkpoint_served_equals_eval_on_2_init_states(tmp_path):
    checkpoint = _untrained_checkpoint(tmp_path / "ckpt")
    _check_served_equals_eval(checkpoint, tmp_path, episodes=2, max_steps=12)


@pytest.mark.slow
def test_trained_checkpoint_served_equals_eval_on_10_init_states(tmp_path):
    """A checkpoint of ``libero_object_demo`` trained for a few steps on two scripted episodes."""
    from pointact.envs.libero.collect import LiberoCollectConfig, collect_libero
    from pointact.eval.demo import demo_train_config, stage_train
    from pointact.train.experiments import LIBERO_DEMO_CAMERAS, LIBERO_DEMO_IMAGE_SIZE

    store = tmp_path / "episodes"
    collect_libero(LiberoCollectConfig(suite="object", task_ids=(0,), episodes_per_task=2, workers=1,
                                       cameras=LIBERO_DEMO_CAMERAS, image_size=LIBERO_DEMO_IMAGE_SIZE), store,
                   progress=False)
    cfg = demo_train_config(tmp_path, store, "libero_object_demo", overrides=(
        "global_batch_size=4", "num_workers=0", "schedule.warmup_steps=1", "logger=none"), steps=8)
    checkpoint = stage_train(cfg, force=False, progress=False)
    rows = _check_served_equals_eval(checkpoint, tmp_path, episodes=10, max_steps=40)
    assert len(rows) == 10
