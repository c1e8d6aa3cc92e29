"""PointTransformerV3 end to end on tiny configs: batch invariance, bad input, checkpoints, presets."""

from __future__ import annotations

import math

import pytest
import torch

from pointact.ptv3 import (
    CheckpointMismatchError,
    Point,
    PointTransformerV3,
    PTv3Config,
    load_pretrained,
    save_pretrained,
)

from .helpers import pack, tabletop_cloud, tiny_config

GRID = 0.02


def _model(**overrides) -> PointTransformerV3:
    torch.manual_seed(0)
    return PointTransformerV3(tiny_config(**overrides)).eval()


def _clouds():
    """Mixed sizes: several windows, a padded single window, and a one-point cloud."""
    one_point = (torch.tensor([[0.1, 0.2, 0.3]]), torch.rand(1, 6, generator=torch.Generator().manual_seed(9)))
    return [tabletop_cloud(300, 1), tabletop_cloud(90, 2), one_point, tabletop_cloud(200, 3)]


def _run(model, clouds, dtype=None):
    coord, feat, offset = pack(clouds)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
        return model(Point.from_batch(coord, feat, offset, GRID))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_batch_invariance(dtype) -> None:
    model = _model()
    clouds = _clouds()
    out = _run(model, clouds, dtype)
    assert out.feat.shape == (sum(c.shape[0] for c, _ in clouds), 16)
    start = 0
    worst = 0.0
    for cloud in clouds:
        alone = _run(model, [cloud], dtype).feat.float()
        part = out.feat[start: start + alone.shape[0]].float()
        start += alone.shape[0]
        worst = max(worst, (part - alone).abs().max().item())
    tol = 1e-5 if dtype == torch.float32 else 0.05  # bf16: ~3 significant digits, O(1) features
    assert worst <= tol, f"sample output changed with its batch-mates by {worst:.3g} ({dtype})"


def test_batch_global_depth_depends_on_batch_mates() -> None:
    """The reference-exact mode is not batch-invariant (Hilbert depth): shows the test above can fail."""
    model = _model(depth_mode="batch_global", enc_depths=(4, 1, 1), enc_patch_size=(8, 8, 8))
    flat = torch.randperm(6**3, generator=torch.Generator().manual_seed(0))[:80]
    cells = torch.stack([flat // 36, (flat // 6) % 6, flat % 6], 1)
    small = ((cells.float() + 0.5) * GRID, torch.rand(80, 6))  # 6 voxels wide: depth 3 alone
    big = tabletop_cloud(300, 5)  # ~30 voxels wide: depth 5
    out = _run(model, [small, big])
    alone = _run(model, [small])
    assert not torch.allclose(out.feat[:80], alone.feat, atol=1e-4)
    per_sample = _model(enc_depths=(4, 1, 1), enc_patch_size=(8, 8, 8))
    torch.testing.assert_close(_run(per_sample, [small, big]).feat[:80], _run(per_sample, [small]).feat)


def test_encoder_mode_and_stages() -> None:
    model = _model(enc_mode=True)
    coord, feat, offset = pack(_clouds())
    with torch.no_grad():
        stages = model.forward_stages(coord, feat, offset, GRID)
        out = model(Point.from_batch(coord, feat, offset, GRID))
    assert [s.feat.shape[1] for s in stages] == [16, 32, 64]
    torch.testing.assert_close(out.feat, stages[-1].feat)
    for s in range(1, 3):
        parent, child = stages[s - 1], stages[s]
        assert torch.equal(child.grid_coord, torch.unique(
            torch.cat([parent.batch[:, None], parent.grid_coord // 2], 1), dim=0)[:, 1:])
        counts = torch.bincount(child.point.pooling_inverse, minlength=child.feat.shape[0]).float()
        mean = torch.zeros_like(child.coord).index_add_(0, child.point.pooling_inverse, parent.coord)
        torch.testing.assert_close(child.coord, mean / counts[:, None])
        assert child.offset[-1] == child.feat.shape[0] and (child.offset.diff() > 0).all()


def test_training_backward_shuffle_and_drop_path() -> None:
    model = PointTransformerV3(tiny_config(drop_path=0.3, shuffle_orders=True)).train()
    coord, feat, offset = pack(_clouds()[:2])
    point = Point.from_batch(coord, feat, offset, GRID)
    torch.manual_seed(1)
    out = model(point)
    out.feat.square().mean().backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not no_grad, f"parameters without finite gradients: {no_grad[:5]}"
    orders = set()
    for seed in range(6):
        torch.manual_seed(seed)
        orders.add(tuple(model.embed(point).serialized_code[:, 0].tolist()))
    assert len(orders) > 1, "orders must be shuffled in training"
    model.eval()
    with torch.no_grad():
        a, b = model(point).feat, model(point).feat
        torch.manual_seed(0)
        model.train()
        c = model(point).feat
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    assert tuple(model.eval().embed(point).serialized_code[:, 0].tolist()) == tuple(
        model.embed(point).serialized_code[:, 0].tolist())


def _clean():
    coord, feat = tabletop_cloud(50, 7)
    return coord, feat, torch.tensor([50])


@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("empty", "empty point cloud"),
        ("nan", "NaN/inf"),
        ("inf", "NaN/inf"),
        ("length", "feat has"),
        ("offset", "offset"),
        ("too_large", "serialization depth"),
        ("duplicate", "share a voxel"),
        ("channels", "in_channels"),
    ],
)
def test_bad_input_raises_value_error(case: str, match: str) -> None:
    model = _model()
    coord, feat, offset = _clean()
    if case == "empty":
        coord, feat, offset = coord[:0], feat[:0], torch.tensor([0])
    elif case == "nan":
        coord = coord.clone()
        coord[3, 1] = math.nan
    elif case == "inf":
        coord = coord.clone()
        coord[5, 0] = math.inf
    elif case == "length":
        feat = feat[:-1]
    elif case == "offset":
        offset = torch.tensor([30, 20])
    elif case == "too_large":
        coord = coord.clone()
        coord[0] = torch.tensor([2000.0, 0.0, 0.0])
    elif case == "duplicate":
        coord = torch.cat([coord, coord[:1] + 1e-4])
        feat = torch.cat([feat, feat[:1]])
        offset = torch.tensor([51])
    elif case == "channels":
        feat = feat[:, :5]
    with pytest.raises(ValueError, match=match):
        model(model.make_point(coord, feat, offset, GRID))


def test_save_load_roundtrip_and_release_file(tmp_path) -> None:
    model = _model(depth_mode="batch_global", layer_scale=0.5, mask_token=True)
    coord, feat, offset = pack(_clouds()[:2])
    with torch.no_grad():
        ref = model(model.make_point(coord, feat, offset, GRID)).feat
    loaded = load_pretrained(save_pretrained(model, tmp_path / "ckpt")).eval()
    assert loaded.config == model.config
    release = tmp_path / "release.pth"
    prefixed = {f"module.backbone.{k}": v for k, v in model.state_dict().items()}
    torch.save({"config": model.config.to_dict() | {"enable_flash": True, "traceable": True},
                "state_dict": prefixed}, release)
    from_release = load_pretrained(release).eval()
    with torch.no_grad():
        for m in (loaded, from_release):
            torch.testing.assert_close(m(m.make_point(coord, feat, offset, GRID)).feat, ref, rtol=0, atol=0)


def test_mismatch_report_lists_keys(tmp_path) -> None:
    model = _model()
    state = model.state_dict()
    state.pop("enc.enc1.block0.attn.qkv.weight")
    state["enc.enc1.block0.extra.weight"] = torch.zeros(1)
    state["embedding.stem.linear.weight"] = torch.zeros(16, 9)
    torch.save({"config": model.config.to_dict(), "state_dict": state}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointMismatchError) as info:
        load_pretrained(tmp_path / "bad.pth")
    err = info.value
    assert err.missing == ["enc.enc1.block0.attn.qkv.weight"]
    assert err.unexpected == ["enc.enc1.block0.extra.weight"]
    assert err.wrong_shape == [("embedding.stem.linear.weight", (16, 9), (16, 6))]
    text = str(err)
    assert "missing in checkpoint (1)" in text and "(16, 9) vs (16, 6)" in text
    assert isinstance(err, ValueError)


def test_presets_parameter_counts() -> None:
    counts = {}
    for name in ("small", "base", "large"):
        with torch.device("meta"):
            model = PointTransformerV3(getattr(PTv3Config, name)())
        counts[name] = sum(p.numel() for p in model.parameters())
    assert round(counts["large"] / 1e6, 2) == 207.67
    assert counts["small"] < counts["base"] < counts["large"]


def test_config_validation_messages() -> None:
    with pytest.raises(ValueError, match="stride"):
        PTv3Config(stride=(2, 2))
    with pytest.raises(ValueError, match="multiple of num_head"):
        PTv3Config.small(enc_channels=(33, 64, 128, 256, 512))
    with pytest.raises(ValueError, match="order"):
        PTv3Config(order=("z", "peano"))
    with pytest.raises(ValueError, match="depth_mode"):
        PTv3Config(depth_mode="global")
    with pytest.raises(ValueError, match="enable_rpe"):
        PTv3Config.from_dict({"enable_rpe": True})
    cfg = PTv3Config.from_dict({"in_channels": 9, "enc_mode": True, "enable_flash": False, "unknown_key": 1})
    assert cfg.in_channels == 9 and cfg.enc_mode


def test_cast_matmul_weights_keeps_autocast_numerics() -> None:
    model = _model()
    clouds = _clouds()
    ref = _run(model, clouds, torch.bfloat16).feat
    model.cast_matmul_weights(torch.bfloat16)
    assert model.enc.enc1.block0.cpe[0].weight.dtype == torch.bfloat16
    assert model.enc.enc1.block0.norm1[0].weight.dtype == torch.float32
    torch.testing.assert_close(_run(model, clouds, torch.bfloat16).feat, ref, rtol=0, atol=0)
