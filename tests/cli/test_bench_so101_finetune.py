"""``pointact bench so101-finetune`` refuses bad input before collecting or training anything, and reuses an
evaluation only for the weights it read (the whole path runs in ``tests/eval/test_so101_finetune.py``)."""

from __future__ import annotations

import logging
import os
import time

import pytest

from pointact.cli.main import main
from pointact.cli.so101_finetune import eval_stamp
from pointact.policy import make_policy
from pointact.train.experiments import get_config


def _bench(out, *extra):
    return main(["bench", "so101-finetune", "--out", str(out), "--no-progress", *extra])


def _checkpoint(directory, experiment):
    return make_policy(get_config(experiment).policy).save_pretrained(directory)


@pytest.mark.parametrize(("flags", "message"), [
    (["--budgets", "0,10"], "--budgets must be positive"),
    (["--eval-episodes", "0"], "--eval-episodes must be >= 1, got 0"),
    (["--steps", "0"], "--steps must be >= 1, got 0"),
    (["--source-steps", "-5"], "--source-steps must be >= 1, got -5"),
    (["--budgets", "10,600000"], "--budgets 600000 is too large: training seeds"),
    (["--seeds", "0"], "--seeds must be >= 1, got 0"),
])
def test_bad_counts_are_refused_before_anything_runs(tmp_path, caplog, flags, message):
    out = tmp_path / "bench"
    with caplog.at_level(logging.ERROR):
        assert _bench(out, *flags) == 2
    assert message in caplog.text
    assert not out.exists()


def test_a_missing_or_incompatible_source_checkpoint_is_refused_before_collecting(tmp_path, caplog):
    out = tmp_path / "bench"
    with caplog.at_level(logging.ERROR):
        assert _bench(out, "--init-from", str(tmp_path / "no_such_run")) == 2
    assert "no such directory" in caplog.text and not out.exists()

    # the Meta-World demo with hand-offset point features: another expert input than so101_pick_place's
    hand_offset = _checkpoint(tmp_path / "metaworld_demo", "metaworld_demo")
    caplog.clear()
    with caplog.at_level(logging.ERROR):
        assert _bench(out, "--init-from", str(hand_offset)) == 2
    assert "policy.ptv3.in_channels: 9 != 6" in caplog.text and not out.exists()


def test_the_source_experiments_checkpoint_passes_the_check(tmp_path):
    from argparse import Namespace

    from pointact.cli.so101_finetune import SOURCE_EXPERIMENT, check_arguments

    source = _checkpoint(tmp_path / "source", SOURCE_EXPERIMENT)
    args = Namespace(budgets=[25, 10, 25], eval_episodes=20, eval_max_steps=100, steps=None, source_steps=None,
                     source_episodes=20, workers=2, init_from=str(source), out=str(tmp_path / "bench"), seeds=None)
    assert check_arguments(args) == [10, 25]


def test_an_evaluation_is_reused_only_for_the_weights_it_read(tmp_path):
    step = _checkpoint(tmp_path / "checkpoints" / "step_00000200", "so101_pick_place")
    last = tmp_path / "checkpoints" / "last"
    last.symlink_to(step.name)
    assert eval_stamp(last, 20, 100) == eval_stamp(step, 20, 100)  # the reused run returns `last`
    assert eval_stamp(step, 20, 100) != eval_stamp(step, 10, 100)
    before = eval_stamp(last, 20, 100)
    weights = step / "model.safetensors"
    later = time.time() + 5
    os.utime(weights, (later, later))  # retrained to the same step count: other weights in the same place
    assert eval_stamp(last, 20, 100) != before


def test_training_seeds_get_their_own_runs_and_seed_0_keeps_the_single_seed_run(tmp_path):
    from pointact.cli.so101_finetune import arm_config, format_table

    source = tmp_path / "source"
    one = arm_config(tmp_path, "finetuned", 25, source, 3000)
    zero = arm_config(tmp_path, "finetuned", 25, source, 3000, seed=0)
    two = arm_config(tmp_path, "finetuned", 25, source, 3000, seed=2)
    assert zero == one and one.output_dir.endswith("finetuned_25/train")  # the runs of a one-seed bench are reused
    assert two.output_dir.endswith("finetuned_25_seed2/train") and two.seed == 2 and two.data.seed == 2
    assert two.data.episodes == one.data.episodes == tuple(range(25)) and two.init_from == str(source)
    row = {"rate": 0.5, "ci_low": 0.35, "ci_high": 0.65, "successes": 20, "trials": 40, "seed_successes": [12, 8]}
    rows = {"scratch": {"25": dict(row)}, "finetuned": {"25": {**row, "seed_successes": [20]}}}
    table = format_table(rows, [25], {"rate": None})
    assert "| scratch | 50% [35, 65] (20/40); seeds 12 / 8 |" in table
    assert "| finetuned | 50% [35, 65] (20/40) |" in table


def test_the_source_is_named_by_its_resolved_checkpoint(tmp_path):
    """The fine-tuned runs' ``init_from`` is the source path: ``last`` of a reused source run and the
    ``step_*`` directory a fresh one returns must be the same string, or a second call retrains them."""
    from argparse import Namespace

    from pointact.cli.so101_finetune import source_checkpoint

    step = tmp_path / "checkpoints" / "step_00003600"
    step.mkdir(parents=True)
    (tmp_path / "checkpoints" / "last").symlink_to(step.name)
    via_last = source_checkpoint(Namespace(init_from=str(tmp_path / "checkpoints" / "last")), tmp_path, False)
    via_step = source_checkpoint(Namespace(init_from=str(step)), tmp_path, False)
    assert via_last == via_step == step.resolve()
