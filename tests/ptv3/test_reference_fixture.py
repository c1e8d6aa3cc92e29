"""Reproduce the reference PTv3 fixtures (``fixtures/ptv3_reference*``) stage by stage.

Generic over fixtures of that format: the config comes from ``config.json``, the stages and orders
from the arrays present in ``expected.npz``; see the fixture README for the comparison rules.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pointact.ptv3 import PTv3Config, load_pretrained

#: Measured on CPU (AMD EPYC, AVX2; 1 and 2 threads): feature max |diff| per stage 1.2e-6, 1.9e-6,
#: 2.5e-6, 4.8e-6, 5.0e-6, every debug intermediate <= 5.0e-6 (|feat| <= 9.1, so ~5 float32 ulp).
#: The tolerance is twice the largest: other CPUs' kernels may round differently, a wrong operation
#: (a LayerNorm eps, a tanh GELU, a neighbour off by one) moves features by far more.
FLOAT_TOL = 1e-5
#: pooled coordinates are means of float32 coordinates: measured max |diff| 2.4e-7
COORD_TOL = 1e-6


def _fixture_dirs(root: Path) -> list[Path]:
    return sorted(
        p for p in root.glob("ptv3_reference*")
        if (p / "config.json").is_file() and (p / "expected.npz").is_file() and (p / "input.npz").is_file()
    )


@pytest.fixture(scope="module")
def fixture_sets(fixtures_dir: Path) -> list[Path]:
    dirs = _fixture_dirs(fixtures_dir)
    # the fixture ships in tests/fixtures/: its absence is a broken checkout, not a reason to skip
    assert dirs, f"no PTv3 reference fixture (ptv3_reference*/ with config.json, input.npz, expected.npz) under {fixtures_dir}"
    return dirs


def _run(fixture: Path, depth_mode: str):
    model = load_pretrained(fixture, depth_mode=depth_mode).eval()
    inputs = np.load(fixture / "input.npz", allow_pickle=False)
    with torch.no_grad():
        stages = model.forward_stages(
            torch.from_numpy(inputs["coord"]), torch.from_numpy(inputs["feat"]),
            torch.from_numpy(inputs["offset"]), float(inputs["grid_size"]),
        )
    return model, inputs, stages


def _stage_ids(expected) -> list[int]:
    ids = []
    while f"feat_{len(ids)}" in expected.files:
        ids.append(len(ids))
    return ids


@pytest.mark.parametrize("depth_mode", ["batch_global", "per_sample"])
def test_reference_stages(fixture_sets: list[Path], depth_mode: str) -> None:
    for fixture in fixture_sets:
        expected = np.load(fixture / "expected.npz", allow_pickle=False)
        _, inputs, stages = _run(fixture, depth_mode)
        config = json.loads((fixture / "config.json").read_text())
        orders = [o.replace("-", "_") for o in config["order"]]
        ids = _stage_ids(expected)
        assert ids, f"{fixture}: expected.npz has no feat_0"
        # Per-sample depth changes a sample's Hilbert curves only where its depth differs from the
        # batch-global one; features can then differ only if a Hilbert order shapes them.
        reference = json.loads((fixture / "reference.json").read_text()) if (
            fixture / "reference.json").is_file() else {}
        affects = reference.get("order_affects_features", {})
        hilbert_shapes = any(v for k, v in affects.items() if "hilbert" in k) if affects else True
        depths_agree = True
        assert len(stages) == len(ids), f"{fixture}: model has {len(stages)} stages, fixture {len(ids)}"
        np.testing.assert_array_equal(stages[0].grid_coord.numpy(), inputs["grid_coord"])
        for s in ids:
            out = stages[s]
            where = f"{fixture.name} stage {s} ({depth_mode})"
            depths_agree = depths_agree and bool((out.point.serialized_depth == int(expected[f"depth_{s}"])).all())
            if depth_mode == "batch_global" or not hilbert_shapes or depths_agree:
                diff = np.abs(out.feat.numpy() - expected[f"feat_{s}"]).max()
                assert diff <= FLOAT_TOL, f"{where}: feat max|diff| {diff:.3g} > {FLOAT_TOL}"
            np.testing.assert_allclose(out.coord.numpy(), expected[f"coord_{s}"], rtol=0, atol=COORD_TOL,
                                       err_msg=where)
            for name, value in (("grid_coord", out.grid_coord), ("offset", out.offset), ("batch", out.batch)):
                np.testing.assert_array_equal(value.numpy(), expected[f"{name}_{s}"], err_msg=f"{where} {name}")
            point = out.point
            if s > 0 and f"pooling_inverse_{s}" in expected.files:
                np.testing.assert_array_equal(point.pooling_inverse.numpy(), expected[f"pooling_inverse_{s}"])
            global_depth = int(expected[f"depth_{s}"])
            assert int(point.serialized_depth.max()) == global_depth, where
            for k, name in enumerate(orders):
                # z curves do not depend on the depth: exact in both modes; Hilbert only batch-global
                exact = depth_mode == "batch_global" or name.startswith("z")
                if not exact:
                    continue
                for kind, value in (("code", point.serialized_code), ("order", point.serialized_order),
                                    ("inverse", point.serialized_inverse)):
                    key = f"{kind}_{name}_{s}"
                    if key in expected.files:
                        np.testing.assert_array_equal(value[k].numpy(), expected[key], err_msg=f"{where} {key}")
            if depth_mode == "batch_global":
                assert (point.serialized_depth == global_depth).all(), where


def test_reference_debug_intermediates(fixture_sets: list[Path]) -> None:
    """Embedding, every block and every pooling output match too (localises a failure)."""
    for fixture in fixture_sets:
        expected = np.load(fixture / "expected.npz", allow_pickle=False)
        model, inputs, _ = _run(fixture, "batch_global")
        point = model.make_point(torch.from_numpy(inputs["coord"]), torch.from_numpy(inputs["feat"]),
                                 torch.from_numpy(inputs["offset"]), float(inputs["grid_size"]))
        checked = 0
        with torch.no_grad():
            point = model.embed(point)
            if "embed_feat" in expected.files:
                np.testing.assert_allclose(point.feat.numpy(), expected["embed_feat"], atol=FLOAT_TOL, rtol=0)
                checked += 1
            for s, stage in enumerate(model.enc.values()):
                for name, module in stage.items():
                    point = module(point)
                    key = f"pool_feat_{s}" if name == "down" else f"block_feat_{s}_{name[len('block'):]}"
                    if key in expected.files:
                        np.testing.assert_allclose(point.feat.numpy(), expected[key], atol=FLOAT_TOL, rtol=0,
                                                   err_msg=f"{fixture.name} {key}")
                        checked += 1
        assert checked > 0 or "embed_feat" not in expected.files


def test_per_sample_depth_equals_reference_for_single_sample(fixture_sets: list[Path]) -> None:
    """For a batch of one, per-sample depth is the reference's depth: Hilbert codes agree too."""
    fixture = fixture_sets[0]
    inputs = np.load(fixture / "input.npz", allow_pickle=False)
    n0 = int(inputs["offset"][0])
    coord = torch.from_numpy(inputs["coord"][:n0])
    feat = torch.from_numpy(inputs["feat"][:n0])
    offset = torch.tensor([n0])
    outs = {}
    for mode in ("per_sample", "batch_global"):
        model = load_pretrained(fixture, depth_mode=mode).eval()
        with torch.no_grad():
            outs[mode] = model.forward_stages(coord, feat, offset, float(inputs["grid_size"]))
    for a, b in zip(outs["per_sample"], outs["batch_global"]):
        assert torch.equal(a.point.serialized_code, b.point.serialized_code)
        torch.testing.assert_close(a.feat, b.feat, rtol=0, atol=0)


def test_fixture_config_roundtrip(fixture_sets: list[Path]) -> None:
    for fixture in fixture_sets:
        raw = json.loads((fixture / "config.json").read_text())
        cfg = PTv3Config.from_dict(raw)
        assert PTv3Config.from_dict(cfg.to_dict()) == cfg
        assert list(cfg.enc_channels) == list(raw["enc_channels"])
