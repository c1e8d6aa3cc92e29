"""`pointact train`: listing, name/field hints, printing the resolved config, a tiny real run + resume."""

from __future__ import annotations

import json

import pytest
import torch

from pointact.cli.main import main


def test_list_names_every_experiment(capsys):
    assert main(["train", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ("libero_spatial_pointact", "rlbench10_pointact", "libero_spatial_gr00t_multiscale_64", "metaworld_demo"):
        assert name in out


def test_unknown_name_and_field_exit_2_with_hints(capsys):
    assert main(["train", "metaworld_dmo"]) == 2
    assert "did you mean 'metaworld_demo'" in capsys.readouterr().err
    assert main(["train", "metaworld_demo", "--optim.lrr=3"]) == 2
    assert "did you mean --optim.lr" in capsys.readouterr().err


def test_print_config_applies_overrides_in_any_order(capsys):
    assert main(["train", "metaworld_demo", "--steps", "7", "--print-config", "--optim.lr=1e-3"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["steps"] == 7 and cfg["optim"]["lr"] == 1e-3 and cfg["name"] == "metaworld_demo"


def test_no_progress_is_a_flag_before_or_after_the_name(capsys):
    for argv in (["train", "--no-progress", "metaworld_demo"], ["train", "metaworld_demo", "--no-progress"]):
        assert main([*argv, "--print-config"]) == 0, capsys.readouterr().err  # not taken for a config field
        assert json.loads(capsys.readouterr().out)["name"] == "metaworld_demo"


@pytest.mark.slow
def test_cli_trains_the_demo_experiment_and_resumes_exactly(tmp_path, capsys, caplog):
    """`pointact train metaworld_demo` on a Meta-World-shaped store: 1 step + `--resume` to 2 steps equals 2 steps
    (constant lr, so the schedule does not depend on the run length)."""
    from pointact.policy import load_policy
    from tests.train._store import write_tiny_store

    store = write_tiny_store(tmp_path / "mw.zarr", cams=("corner4", "corner"), gripper_action=True)
    common = [
        f"--data.root={store}", "--schedule.decay=constant", "--schedule.warmup_steps=0", "--global_batch_size=2",
        "--policy.point_cloud.max_points=64", "--logger=none", "--num_workers=0",  # the data side reads the policy's
        "--log_every=1", "--ckpt_every=1", "--cpu",
        *[f"--policy.point_cloud.workspace_{m}={v}" for m, v in (("min", "-1,-1,-1"), ("max", "1,1,1"))],
    ]  # fmt: skip
    capsys.readouterr()
    with caplog.at_level("INFO", logger="pointact.train.trainer"):
        assert main(["train", "metaworld_demo", *common, "--steps=2", f"--output_dir={tmp_path / 'full'}",
                     "--no-progress"]) == 0
    assert "metaworld_demo:" not in capsys.readouterr().err  # no bar (its description is the run name)
    assert [r.getMessage().split()[1] for r in caplog.records if r.getMessage().startswith("step ")] == ["1/2", "2/2"]
    assert main(["train", "metaworld_demo", *common, "--steps=1", f"--output_dir={tmp_path / 'split'}"]) == 0
    assert main(["train", "metaworld_demo", "--resume", *common, "--steps=2", f"--output_dir={tmp_path / 'split'}"]) == 0
    a = load_policy(tmp_path / "full/checkpoints/last").state_dict()
    b = load_policy(tmp_path / "split/checkpoints/last").state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=key)
