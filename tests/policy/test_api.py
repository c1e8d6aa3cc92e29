"""The policy API on every registered policy type: forward / predict / save-load /
batch invariance / gradients / input errors."""

import json

import pytest
import torch

from pointact.policy import POLICY_CONFIGS, Policy, load_policy, make_policy, policy_config_from_dict
from pointact.policy.factory import POLICY_CLASSES
from pointact.policy.normalize import compute_norm_stats

from ._synth import make_batch, select
from .conftest import VARIANTS


def _batch_for(cfg, counts=(60, 23, 150), seed=0):
    return make_batch(list(counts), state_dim=cfg.state_dim, action_dim=cfg.action_dim, chunk=cfg.chunk_size,
                      seed=seed, keypoint=getattr(cfg, "head", "") == "classification")


def _with_stats(policy, batch):
    policy.set_norm_stats({"state": compute_norm_stats(batch["state"].numpy() * 2 + 1),
                           "action": compute_norm_stats(batch["action"].numpy().reshape(-1, batch["action"].shape[-1]))})
    return policy


def test_every_registered_type_has_a_config_and_a_class():
    assert set(POLICY_CONFIGS) == set(POLICY_CLASSES) == {"pointact", "gr00t", "eo1"}


def test_forward_and_predict(variant):
    cfg = VARIANTS[variant]()
    policy = make_policy(cfg)
    batch = _batch_for(cfg)
    loss, metrics = policy(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert float(metrics["loss"]) == pytest.approx(float(loss.detach()))
    # detached device tensors (the trainer reads them at logging steps only: no host sync per step)
    assert len(metrics) >= 2 and all(isinstance(v, torch.Tensor) and v.ndim == 0 and not v.requires_grad
                                     for v in metrics.values())
    policy.eval()
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (3, cfg.chunk_size, cfg.action_dim) and chunk.dtype == torch.float32
    assert torch.isfinite(chunk).all()


def test_config_json_round_trip(variant):
    cfg = VARIANTS[variant]()
    d = json.loads(json.dumps(cfg.to_dict()))
    assert d["policy_type"] == cfg.policy_type
    assert policy_config_from_dict(d) == cfg


def test_batch_invariance_in_eval_mode(variant):
    cfg = VARIANTS[variant]()
    policy = make_policy(cfg).eval()
    batch = _batch_for(cfg, counts=(70, 9, 200, 33))
    full = policy.predict_action_chunk(batch)
    for i in range(4):
        single = policy.predict_action_chunk(select(batch, [i]))
        torch.testing.assert_close(single[0], full[i], atol=2e-5, rtol=1e-4)
    # reversed order of batch-mates
    rev = policy.predict_action_chunk(select(batch, [3, 2, 1, 0]))
    torch.testing.assert_close(rev.flip(0), full, atol=2e-5, rtol=1e-4)


def test_save_load_identical_predictions(variant, tmp_path):
    cfg = VARIANTS[variant]()
    batch = _batch_for(cfg)
    policy = _with_stats(make_policy(cfg), batch).eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.01)  # not the init: the weights must really be loaded
    ref = policy.predict_action_chunk(batch)
    policy.save_pretrained(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["policy_type"] == cfg.policy_type
    loaded = load_policy(tmp_path / "ckpt")
    assert type(loaded) is type(policy)
    torch.testing.assert_close(loaded.predict_action_chunk(batch), ref, atol=0, rtol=0)
    torch.testing.assert_close(loaded.state_normalizer.scale, policy.state_normalizer.scale)
    again = Policy.from_pretrained(tmp_path / "ckpt")
    torch.testing.assert_close(again.predict_action_chunk(batch), ref, atol=0, rtol=0)


def test_loading_into_another_config_is_a_clear_error(tmp_path):
    cfg = VARIANTS["pointact_regression"]()
    make_policy(cfg).save_pretrained(tmp_path / "a")
    other = VARIANTS["pointact_regression"](head_hidden=32)
    with pytest.raises(ValueError, match="does not match"):
        Policy.from_pretrained(tmp_path / "a", config=other)
    from pointact.policy import Gr00tPolicy

    with pytest.raises(ValueError, match="not a Gr00tPolicy"):
        Gr00tPolicy.from_pretrained(tmp_path / "a")
    with pytest.raises(ValueError, match=r"config\.json"):
        load_policy(tmp_path / "missing")


@pytest.mark.parametrize("name", ["pointact_regression", "pointact_classification", "gr00t_multiscale"])
def test_gradients_reach_every_trainable_parameter(name):
    cfg = VARIANTS[name]()
    policy = make_policy(cfg)
    loss, _ = policy(_batch_for(cfg))
    loss.backward()
    no_grad = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    if name == "pointact_regression":
        # the regression head reads action tokens only: the point-only updates after the last
        # action read-out of the very last decoder block cannot influence the loss
        last = "expert.dec.dec0.block0."
        no_grad = [n for n in no_grad
                   if not n.startswith((last + "mlp.", last + "norm2.", last + "cross.norm_p."))]
    assert no_grad == []
    if name.startswith("pointact"):
        zero = [n for n, p in policy.named_parameters() if p.grad is not None and p.grad.abs().sum() == 0]
        assert zero == []


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda b: b.update(coord=b["coord"][:0], feat=b["feat"][:0]), "no points"),
        (lambda b: b.update(offset=torch.tensor([60, 60, 233])), "at least one point"),
        (lambda b: b["state"].__setitem__((1, 0), float("nan")), "NaN"),
        (lambda b: b.update(action=b["action"][..., :1]), "action must be"),
        (lambda b: b.update(state=b["state"][:, :2]), "state must be"),
        (lambda b: b.update(offset=torch.tensor([60, 83, 200])), "offset\\[-1\\]"),
        (lambda b: b.update(feat=b["feat"][:-1]), "feat must be"),
        (lambda b: b.update(feat=b["feat"][:, :4]), "in_channels"),
        (lambda b: b.pop("vlm_tokens"), "vlm_tokens"),
        (lambda b: b["coord"].__setitem__((5, 1), float("inf")), "NaN or inf"),
        (lambda b: b["vlm_mask"].__setitem__(1, False), "without any valid token"),
        (lambda b: b.update(vlm_tokens=b["vlm_tokens"][..., :8]), "vlm_tokens must be"),
    ],
)
def test_bad_inputs_raise_clear_errors(mutate, match):
    cfg = VARIANTS["pointact_regression"]()
    policy = make_policy(cfg)
    batch = _batch_for(cfg)
    mutate(batch)
    with pytest.raises(ValueError, match=match):
        policy(batch)


def test_config_validation_messages():
    from pointact.policy import ClassificationConfig, Gr00tConfig, PointACTConfig

    with pytest.raises(ValueError, match="n_action_steps"):
        PointACTConfig.tiny(vlm=None, vlm_token_dim=8, chunk_size=4, n_action_steps=8)
    with pytest.raises(ValueError, match="action_dim must be 7"):
        PointACTConfig.tiny(vlm=None, vlm_token_dim=8, head="classification", action_dim=4)
    with pytest.raises(ValueError, match="vlm_token_dim"):
        Gr00tConfig.tiny(vlm=None)
    with pytest.raises(ValueError, match="use_points"):
        Gr00tConfig.tiny(vlm=None, vlm_token_dim=8, use_points="all")
    with pytest.raises(ValueError, match="bin_size_m"):
        ClassificationConfig(bin_size_m=0)
    with pytest.raises(ValueError, match="in_channels"):
        PointACTConfig.large(point_cloud=PointACTConfig.tiny(vlm=None, vlm_token_dim=8).point_cloud)
    with pytest.raises(ValueError, match="unknown policy_type"):
        policy_config_from_dict({"policy_type": "act"})


@pytest.mark.parametrize("name", ["pointact_regression", "gr00t"])
def test_gradient_checkpointing_gives_the_same_gradients(name):
    cfg = VARIANTS[name]()
    batch = _batch_for(cfg)
    grads = []
    for ckpt in (False, True):
        torch.manual_seed(0)
        policy = make_policy(cfg)
        if ckpt:
            policy.gradient_checkpointing_enable()
        torch.manual_seed(1)  # same flow-matching noise / time for GR00T
        loss, _ = policy(batch)
        loss.backward()
        grads.append({n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for n in grads[0]:
        torch.testing.assert_close(grads[0][n], grads[1][n], atol=1e-6, rtol=1e-4)


def test_multiscale_context_samples_k_distinct_points_per_stage():
    cfg = VARIANTS["gr00t_multiscale"](multiscale_k=8)
    policy = make_policy(cfg).eval()
    batch = _batch_for(cfg, counts=(60, 5, 150))
    ctx = policy.build_context(batch)
    tokens, mask = policy._point_context(ctx)
    n_stages = len(cfg.ptv3.enc_depths)
    assert tokens.shape == (3, 8 * n_stages, cfg.vlm_proj_dim) and mask.shape == (3, 8 * n_stages)
    stages = policy.point_encoder.forward_stages(ctx.coord, ctx.feat, ctx.offset, cfg.grid_size_m)
    for s, st in enumerate(stages):
        counts = torch.diff(st.offset, prepend=st.offset.new_zeros(1))
        torch.testing.assert_close(mask[:, 8 * s: 8 * (s + 1)].sum(1), counts.clamp_max(8))
    # the last-stage variant sees every last-stage point of its sample, and only those
    cfg_last = VARIANTS["gr00t_point"]()
    last = make_policy(cfg_last).eval()
    _, mask_last = last._point_context(last.build_context(batch))
    st = last.point_encoder.forward_stages(ctx.coord, ctx.feat, ctx.offset, cfg.grid_size_m)[-1]
    torch.testing.assert_close(mask_last.sum(1), torch.diff(st.offset, prepend=st.offset.new_zeros(1)))


@pytest.mark.parametrize("name", ["pointact_regression", "gr00t_point"])
def test_feat_norm_standardises_point_features_and_travels_with_the_checkpoint(name, tmp_path):
    """With ``feat_norm="mean_std"`` the expert sees ``(feat - mean) / std``: scaling the raw features
    and the statistics together leaves the prediction unchanged; the statistics are saved and loaded."""
    cfg = VARIANTS[name](feat_norm="mean_std")
    batch = _batch_for(cfg)
    policy = _with_stats(make_policy(cfg), batch).eval()
    assert policy.uses_feat_stats and not make_policy(VARIANTS[name]()).uses_feat_stats
    feat = batch["feat"].numpy()
    policy.set_norm_stats({"feat": compute_norm_stats(feat)})
    ref = policy.predict_action_chunk(batch)
    ctx = policy.build_context(batch)
    torch.testing.assert_close(ctx.feat.mean(0), torch.zeros(feat.shape[1]), atol=1e-5, rtol=0)
    scaled = {**batch, "feat": batch["feat"] * 7.0 + 3.0}
    policy.set_norm_stats({"feat": compute_norm_stats(scaled["feat"].numpy())})
    torch.testing.assert_close(policy.predict_action_chunk(scaled), ref, atol=2e-5, rtol=1e-4)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = load_policy(tmp_path / "ckpt")
    torch.testing.assert_close(loaded.feat_normalizer.scale, policy.feat_normalizer.scale, atol=0, rtol=0)
    torch.testing.assert_close(loaded.predict_action_chunk(scaled), ref, atol=2e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="feat_norm is 'identity'"):
        make_policy(VARIANTS[name]()).set_norm_stats({"feat": compute_norm_stats(feat)})
