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


def test_the_sparsest_keyframe_rule_keeps_pauses_where_the_executor_replays_them(tmp_path):
    """pick-place's pauses and gripper changes replay to success, button-press-topdown's do not (the
    straight move from the start pose to the press hits the button's housing): the stored keyframes
    are the pause rule's for pick-place only, fewer than the motion rule's."""
    import numpy as np

    from pointact.data.store import EpisodeStore
    from pointact.envs.metaworld import MetaWorldEnvConfig
    from pointact.envs.metaworld.collect import collect_metaworld
    from pointact.eval.demo import choose_keyframe_rules

    rules = choose_keyframe_rules(["pick-place", "button-press-topdown"], seeds=2, out=tmp_path)
    assert rules == {"pick-place": "pause", "button-press-topdown": "motion"}
    saved = json.loads((tmp_path / "keyframe_rules.json").read_text())
    assert saved["rules"] == rules and saved["pause_rule_oracle"]["pick-place"] == "2/2"

    env = MetaWorldEnvConfig(image_size=16, cameras=("corner4",), render_depth=False)
    counts = {}
    for rule in ("pause", "motion"):
        store = tmp_path / rule
        collect_metaworld(["pick-place"], 1, store, workers=1, env=env, progress=False, post_success_steps=8,
                          keyframe_rules={"pick-place": rule})
        s = EpisodeStore(store)
        flags = np.flatnonzero(s.lowdim("extra/keyframe").reshape(-1))
        assert s.episode(0)["info"]["keyframe_rule"] == rule and flags.tolist() == s.episode(0)["info"]["keyframes"]
        counts[rule] = len(flags)
    assert 2 <= counts["pause"] < counts["motion"]
    with pytest.raises(ValueError, match="unknown keyframe rule"):
        collect_metaworld(["pick-place"], 1, tmp_path / "bad", workers=1, env=env, progress=False,
                          keyframe_rules={"pick-place": "bends"})
