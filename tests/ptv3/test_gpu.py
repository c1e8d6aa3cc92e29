"""CUDA checks (``gpu`` mark; skipped without a CUDA device), run by ``benchmarks/gpu_check.sh``:
the reference fixture on CUDA, batch invariance on CUDA, a deterministic sparse-conv backward."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pointact.ptv3 import Point, PointTransformerV3, SubMConv3d, load_pretrained, neighbor_table

from .helpers import pack, tabletop_cloud, tiny_config

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]

FLOAT_TOL = 1e-4
GRID = 0.02


@pytest.fixture(autouse=True)
def _no_tf32():
    """float32 GEMMs in full precision (TF32 would break the 1e-4 fixture tolerance)."""
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before


def test_reference_fixture_on_cuda(fixtures_dir: Path) -> None:
    dirs = sorted(p for p in fixtures_dir.glob("ptv3_reference*") if (p / "expected.npz").is_file())
    assert dirs, f"no PTv3 reference fixture under {fixtures_dir}"
    for fixture in dirs:
        model = load_pretrained(fixture, depth_mode="batch_global").eval().cuda()
        inputs = np.load(fixture / "input.npz", allow_pickle=False)
        expected = np.load(fixture / "expected.npz", allow_pickle=False)
        with torch.no_grad():
            stages = model.forward_stages(
                torch.from_numpy(inputs["coord"]).cuda(), torch.from_numpy(inputs["feat"]).cuda(),
                torch.from_numpy(inputs["offset"]).cuda(), float(inputs["grid_size"]),
            )
        for s, out in enumerate(stages):
            if f"feat_{s}" not in expected.files:
                continue
            diff = np.abs(out.feat.cpu().numpy() - expected[f"feat_{s}"]).max()
            assert diff <= FLOAT_TOL, f"{fixture.name} stage {s} on CUDA: max|diff| {diff:.3g} > {FLOAT_TOL}"
            np.testing.assert_array_equal(out.grid_coord.cpu().numpy(), expected[f"grid_coord_{s}"])


def test_batch_invariance_on_cuda() -> None:
    torch.manual_seed(0)
    model = PointTransformerV3(tiny_config()).eval().cuda()
    clouds = [tabletop_cloud(300, 1), tabletop_cloud(90, 2), tabletop_cloud(200, 3)]
    coord, feat, offset = (t.cuda() for t in pack(clouds))
    with torch.no_grad():
        out = model(Point.from_batch(coord, feat, offset, GRID)).feat
        start = 0
        for c, f in clouds:
            alone = model(Point.from_batch(c.cuda(), f.cuda(), torch.tensor([len(c)], device="cuda"), GRID)).feat
            torch.testing.assert_close(out[start: start + len(c)], alone, atol=1e-5, rtol=1e-5)
            start += len(c)


def test_sparse_conv_backward_deterministic_on_cuda() -> None:
    """Two identical forward+backward passes give bit-identical gradients (no atomics), close to CPU."""
    g = torch.Generator().manual_seed(0)
    cells = torch.randperm(16**3, generator=g)[:1500]
    grid = torch.stack([cells // 256, (cells // 16) % 16, cells % 16], 1)
    batch = (torch.arange(1500) >= 700).long()
    feat_cpu = torch.randn(1500, 32, generator=g)
    torch.manual_seed(0)
    conv_cpu = SubMConv3d(32, 48)
    conv = SubMConv3d(32, 48).cuda()
    conv.load_state_dict(conv_cpu.state_dict())

    def grads(module, feat, nbr):
        module.zero_grad(set_to_none=True)
        x = feat.clone().requires_grad_(True)
        out = module(x, nbr)
        out.backward(torch.cos(out.detach()))
        return out.detach(), x.grad, module.weight.grad, module.bias.grad

    nbr = neighbor_table(grid.cuda(), batch.cuda())
    first = grads(conv, feat_cpu.cuda(), nbr)
    second = grads(conv, feat_cpu.cuda(), nbr)
    for a, b in zip(first, second):
        assert torch.equal(a, b), "CUDA sparse-conv forward/backward is not deterministic"
    ref = grads(conv_cpu, feat_cpu, neighbor_table(grid, batch))
    for a, b in zip(first, ref):
        torch.testing.assert_close(a.cpu(), b, atol=1e-4, rtol=1e-4)
