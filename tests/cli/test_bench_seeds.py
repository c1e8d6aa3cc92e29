"""``pointact bench seeds`` on the tiny demo run: the demo is seed 0, one more seed trains, the table and
``seeds.json`` hold both; bad usage says what to fix."""

from __future__ import annotations

import json

import pytest

from tests.cli.conftest import TINY_DEMO, explain, run_cli

pytestmark = pytest.mark.sim

#: the tiny demo's training settings, so seed 0 is the demo's own run
SETS = [a for i, a in enumerate(TINY_DEMO) if a == "--set" or (i and TINY_DEMO[i - 1] == "--set")]


def test_seeds_reuse_the_demo_as_seed_0_train_the_others_and_report_the_spread(demo_dir, tmp_path):
    out = tmp_path / "seeds"
    proc = run_cli("bench", "seeds", "--demo", demo_dir, "--seeds", "2", "--steps", "2", "--workers", "1",
                   "--no-progress", "--out", out, *SETS)
    assert proc.returncode == 0, explain(proc)
    assert "seed 0: the demo run" in proc.stderr, explain(proc)
    assert not (out / "seed_0" / "train").exists()  # reused, not retrained
    assert (out / "seed_1" / "train" / "checkpoints" / "last" / "model.safetensors").is_file()
    report = json.loads((out / "seeds.json").read_text())
    reach = report["summary"]["tasks"]["reach"]
    demo = json.loads((demo_dir / "eval" / "results.json").read_text())["tasks"]["reach"]
    assert report["summary"]["seeds"] == [0, 1] and reach["rates"][0] == demo["rate"]
    assert reach["pooled"]["trials"] == 2 and report["eval_episodes"] == 1 and report["steps"] == 2
    saved = json.loads((out / "seed_1" / "train" / "train_config.json").read_text())
    assert saved["seed"] == 1 and saved["data"]["seed"] == 1  # the draw differs, nothing else
    assert (out / "seeds.png").is_file() and "mean ± sd" in proc.stdout and "reach" in proc.stdout
    # a task the store lacks, or no seed at all: exit 2 with what to do
    proc = run_cli("bench", "seeds", "--demo", demo_dir, "--tasks", "push", "--steps", "2", "--out", out, *SETS)
    assert proc.returncode == 2 and "holds ['reach']" in proc.stderr, explain(proc)
    proc = run_cli("bench", "seeds", "--demo", demo_dir, "--seeds", "0", "--out", out)
    assert proc.returncode == 2 and "--seeds must be >= 1" in proc.stderr, explain(proc)
