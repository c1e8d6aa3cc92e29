"""The keyframe oracle end to end on the real simulator: ``pointact bench keyframe-oracle`` and its outcomes."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

pytest.importorskip("metaworld")

from pointact.envs.metaworld import EVAL_SEED_BASE

pytestmark = pytest.mark.sim

TASKS = ["window-open", "push"]


def test_oracle_cli_on_two_tasks_and_two_seeds(tmp_path):
    from pointact.cli.main import main as cli_main
    from pointact.eval.keyframe_oracle import OUTCOMES

    out = tmp_path / "oracle"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = cli_main(["bench", "keyframe-oracle", "--tasks", ",".join(TASKS), "--seeds", "2", "--workers", "1",
                       "--out", str(out), "--no-progress"])
    assert rc == 0
    res = json.loads((out / "oracle.json").read_text())
    assert list(res["tasks"]) == TASKS and (out / "oracle.png").stat().st_size > 1000
    table = (out / "oracle.md").read_text()
    assert table.splitlines()[0].startswith("| task |") and "| window-open |" in table and table in printed.getvalue() + "\n"
    for task, block in res["tasks"].items():
        mine = [e for e in res["episodes"] if e["task"] == task]
        assert [e["seed"] for e in mine] == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1]
        assert block["trials"] + block["expert_failures"] == 2
        # every episode has one outcome, and the success counts are those outcomes
        assert sum(block["outcomes"].values()) == block["trials"]
        assert block["outcomes"].get("success", 0) == block["successes"] == sum(e["success"] for e in mine)
        assert all(e["outcome"] in OUTCOMES and e["keyframes"] >= 1 for e in mine)
        # the replay asked for the rule's keyframes, in order, until the task was done
        for e in mine:
            assert len(e["targets"]) <= len(e["rule_keyframes"]) + 3  # + the idle repeats of the last pose
        assert block["mean_keyframes"] >= 2
    # the motion rule and the straight-line executor solve both (the expert slides the window in one sweep)
    assert res["tasks"]["window-open"]["successes"] == 2 and res["tasks"]["push"]["successes"] == 2


def test_the_pause_rule_with_the_old_executor_fails_a_sliding_task(tmp_path):
    """The same replay with the keyframe rule of pauses and gripper changes only and the per-axis
    executor with its approach from above (the settings before the motion rule) does not open the window."""
    from pointact.eval.keyframe_oracle import OracleConfig, format_oracle_markdown, run_keyframe_oracle

    old = OracleConfig(seeds=2, bend_tol_cm=None, contact_onsets=False,
                       executor=(("approach", "unless_holding"), ("straight_line", False), ("max_target_offset_m", 0.0),
                                 ("contact_stall_steps", 0)))
    before = run_keyframe_oracle(["window-open"], old)
    after = run_keyframe_oracle(["window-open"], OracleConfig(seeds=2))
    b, a = before["tasks"]["window-open"], after["tasks"]["window-open"]
    assert b["successes"] == 0 and a["successes"] == 2
    assert max(len(e["rule_keyframes"]) for e in before["episodes"]) < min(
        len(e["rule_keyframes"]) for e in after["episodes"])
    assert "| window-open | 0/2 | 2/2 (100%) |" in format_oracle_markdown(after, before)
    with pytest.raises(ValueError, match="unknown executor setting"):
        OracleConfig(executor=(("speed", 2),))


@pytest.mark.parametrize(("task", "seed", "max_keyframes"),
                         [("hand-insert", 1, 6), ("disassemble", 0, 13), ("handle-pull-side", 4, 14)])
def test_the_rule_keeps_the_grasp_of_a_hand_that_never_pauses_and_one_stop_per_creep(task, seed, max_keyframes):
    """Three expert episodes the rule used to miss (docs/results.md, "Keyframe oracle"): the hand-insert
    expert closes while it descends without pausing (the gripper change sat at the command, 5 cm
    above the object, and the replay closed the fist in the air); the disassemble expert creeps
    around the wrench (a stop keyframe every 5 frames: 18 keyframes, the replay ran out of
    predictions); the handle-pull-side hand bounces while its fingers close at part effort (the
    change sat at the turn of the bounce, 3 cm above the handle, and the replay pressed the handle
    down with open fingers). All three replays now solve the task."""
    from pointact.envs.metaworld import MetaWorldEnv, MetaWorldEnvConfig
    from pointact.eval.keyframe_oracle import OracleConfig, oracle_episode

    env = MetaWorldEnv(MetaWorldEnvConfig(task=task, render_depth=False, image_size=16, cameras=("corner4",)))
    try:
        rec = oracle_episode(env, EVAL_SEED_BASE + seed, OracleConfig(seeds=1).resolved())
    finally:
        env.close()
    assert rec["expert_success"] and rec["outcome"] == "success", rec["outcome"]
    assert len(rec["rule_keyframes"]) <= max_keyframes
