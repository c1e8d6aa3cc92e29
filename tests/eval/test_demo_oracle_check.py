"""``pointact demo --head classification`` checks the keyframe oracle of its tasks before it collects or trains."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

pytest.importorskip("metaworld")

pytestmark = pytest.mark.sim


def test_demo_stops_before_training_on_a_task_whose_oracle_fails(tmp_path):
    from pointact.cli.main import main as cli_main

    out = tmp_path / "demo"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = cli_main(["demo", "--head", "classification", "--tasks", "pick-out-of-hole,push", "--oracle-seeds", "1",
                       "--workers", "1", "--out", str(out), "--no-progress"])
    message = err.getvalue()
    assert rc == 2, message
    # the failing task is named with its oracle score and failure kind, the passing one is not; nothing was collected
    assert "keyframe oracle" in message and "pick-out-of-hole (0/1: " in message and "push (" not in message
    assert "--skip-oracle-check" in message and "pointact bench keyframe-oracle --tasks pick-out-of-hole" in message
    assert not (out / "episodes").exists()
    check = json.loads((out / "oracle_check.json").read_text())
    assert check["tasks"]["push"]["successes"] == 1 and check["tasks"]["pick-out-of-hole"]["successes"] == 0


def test_the_oracle_check_passes_the_keyframe_demo_tasks():
    from pointact.eval.demo import check_keyframe_oracle
    from pointact.train.experiments import KEYFRAME_DEMO_TASKS

    results = check_keyframe_oracle(KEYFRAME_DEMO_TASKS, seeds=1)
    assert all(b["successes"] == 1 for b in results["tasks"].values()), results["tasks"]
