"""Fine-tuning from a trained policy checkpoint: what is kept, re-initialised, dropped; bad checkpoints."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from pointact.policy import Gr00tConfig, PointACTConfig, make_policy
from pointact.train.init_from import InitFromError, check_init_from, init_from_checkpoint

TOKEN_DIM = 16


def _pointact(**kw):
    return PointACTConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM, **kw)


def _gr00t(**kw):
    return Gr00tConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM, **kw)


def _checkpoint(tmp_path, cfg, seed=0):
    torch.manual_seed(seed)
    policy = make_policy(cfg)
    return policy.save_pretrained(tmp_path / "src"), policy


def _fresh(cfg, seed=1):
    torch.manual_seed(seed)  # another seed than the source: every kept tensor must come from the checkpoint
    return make_policy(cfg)


def _assert_kept_exactly(policy, ckpt, report):
    sd, own = load_file(str(ckpt / "model.safetensors")), policy.state_dict()
    assert report.kept
    for key in report.kept:
        assert torch.equal(own[key], sd[key]), f"{key} is not bit-identical to the checkpoint"


@pytest.mark.parametrize(
    ("make", "state_keys", "action_keys"),
    [
        (_pointact, ("expert.state_mlp.",), ("head.",)),
        (lambda **kw: _gr00t(**kw), ("state_encoder.",), ("action_in.", "action_out.")),
        (lambda **kw: _gr00t(use_points="last_stage", **kw), ("state_encoder.",), ("action_in.", "action_out.")),
    ],
    ids=["pointact_regression", "gr00t", "gr00t_point"],
)
def test_other_state_and_action_dims_keep_the_expert_and_reinit_the_rest(tmp_path, make, state_keys, action_keys):
    ckpt, _ = _checkpoint(tmp_path, make(state_dim=4, action_dim=4))
    policy = _fresh(make(state_dim=6, action_dim=3))
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    report = init_from_checkpoint(policy, ckpt)

    _assert_kept_exactly(policy, ckpt, report)
    assert any(k.startswith("vlm_proj.") for k in report.kept)
    for key, reason in report.reinitialised.items():  # left exactly as the new policy built them
        assert torch.equal(policy.state_dict()[key], before[key]), key
        assert reason
    re = set(report.reinitialised)
    assert any(k.startswith(state_keys) for k in re) and any(k.startswith(action_keys) for k in re)
    assert not any(k.startswith(state_keys + action_keys) for k in report.kept)
    assert "state_dim: 4 -> 6" in report.groups["state"] and "action_dim: 4 -> 3" in report.groups["action"]
    assert report.groups["expert"] == "kept"
    assert {k for k in report.dropped} >= {k for k in re if not k.startswith(("state_norm", "action_norm"))}
    # every tensor of the new policy is accounted for exactly once
    assert set(report.kept) | re == set(policy.state_dict()) and not set(report.kept) & re


def test_same_embodiment_keeps_everything_but_the_statistics(tmp_path):
    ckpt, _ = _checkpoint(tmp_path, _pointact(state_dim=4, action_dim=4))
    policy = _fresh(_pointact(state_dim=4, action_dim=4, dropout=0.1))  # a training switch may differ
    report = init_from_checkpoint(policy, ckpt)
    _assert_kept_exactly(policy, ckpt, report)
    assert report.groups["state"] == report.groups["action"] == "kept"
    assert all(k.startswith(("state_normalizer.", "action_normalizer.")) for k in report.reinitialised)
    assert not report.dropped


def test_layout_change_and_forced_groups_reinitialise(tmp_path):
    ckpt, _ = _checkpoint(tmp_path, _pointact(state_dim=4, action_dim=4))
    layout = {"state": [{"kind": "position", "start": 0, "stop": 3}], "action": [{"kind": "delta", "start": 0, "stop": 3}]}
    (ckpt / "train_config.json").write_text(json.dumps({"data": {"layout": layout}}))
    other = {"data": {"layout": {"state": layout["state"], "action": [{"kind": "other", "start": 0, "stop": 4}]}}}
    policy = _fresh(_pointact(state_dim=4, action_dim=4))
    report = init_from_checkpoint(policy, ckpt, train_config=other, reinit=("state",))
    assert "data.layout.action" in report.groups["action"]
    assert report.groups["state"] == "requested by init_reinit"
    assert any(k.startswith("head.") for k in report.reinitialised)


def test_classification_head_kept_across_state_dims_and_dropped_for_regression(tmp_path):
    ckpt, _ = _checkpoint(tmp_path, _pointact(head="classification", state_dim=8))
    report = init_from_checkpoint(_fresh(_pointact(head="classification", state_dim=4)), ckpt)
    assert report.groups["action"] == "kept" and "state_dim: 8 -> 4" in report.groups["state"]
    assert any(k.startswith("head.") for k in report.kept)

    policy = _fresh(_pointact(state_dim=4, action_dim=7))  # classification -> regression
    report = init_from_checkpoint(policy, ckpt)
    _assert_kept_exactly(policy, ckpt, report)
    assert "head: 'classification' -> 'regression'" in report.groups["action"]
    assert any(k.startswith("head.rot_out") for k in report.dropped)  # the old head has no place


def test_another_policy_type_is_refused_naming_both(tmp_path):
    ckpt, _ = _checkpoint(tmp_path, _gr00t(state_dim=4, action_dim=4))
    with pytest.raises(InitFromError, match=r"'gr00t' policy, this experiment trains a 'pointact'"):
        init_from_checkpoint(_fresh(_pointact(state_dim=4, action_dim=4)), ckpt)


def test_incompatible_expert_is_refused_naming_the_fields(tmp_path):
    from pointact.policy._tiny import tiny_ptv3_config

    ckpt, _ = _checkpoint(tmp_path, _pointact())
    wider = tiny_ptv3_config(in_channels=9)
    with pytest.raises(InitFromError, match=r"policy\.ptv3\.in_channels: 6 != 9") as err:
        init_from_checkpoint(_fresh(_pointact(ptv3=wider, point_cloud={"features": "xyz_rgb_normal"})), ckpt)
    assert "expert tensors of another shape" in str(err.value)
    ckpt2, _ = _checkpoint(tmp_path / "g", _gr00t())
    with pytest.raises(InitFromError, match=r"policy\.use_points: 'none' != 'last_stage'"):
        init_from_checkpoint(_fresh(_gr00t(use_points="last_stage")), ckpt2)
    with pytest.raises(InitFromError, match="not a policy checkpoint"):
        init_from_checkpoint(_fresh(_pointact()), tmp_path)


def test_check_init_from_refuses_before_training_from_the_config_alone(tmp_path):
    from pointact.policy._tiny import tiny_ptv3_config

    ckpt, _ = _checkpoint(tmp_path, _pointact(state_dim=4, action_dim=4))
    check_init_from(ckpt, _pointact(state_dim=6, action_dim=6).to_dict())  # another embodiment: fine
    wider = _pointact(ptv3=tiny_ptv3_config(in_channels=9), point_cloud={"features": "xyz_rgb_normal"})
    with pytest.raises(InitFromError, match=r"policy\.ptv3\.in_channels: 6 != 9"):
        check_init_from(ckpt, wider.to_dict())
    with pytest.raises(InitFromError, match=r"'pointact' policy, this experiment trains a 'gr00t'"):
        check_init_from(ckpt, _gr00t().to_dict())
    with pytest.raises(InitFromError, match="no such directory"):
        check_init_from(tmp_path / "missing", _pointact().to_dict())
    with pytest.raises(InitFromError, match="not a policy checkpoint"):
        check_init_from(tmp_path, _pointact().to_dict())
