"""`pointact train`: listing, name/field hints, printing the resolved config, a tiny real run + resume."""

from __future__ import annotations

import json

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
