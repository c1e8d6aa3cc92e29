"""`pointact probe`: R², saliency shares and displacement sensitivity on a real tiny checkpoint and store."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pointact.viz.probe import ProbeConfig, _object_masks, _r2


def test_r2_and_object_masks():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(200, 3))
    np.testing.assert_allclose(_r2(true, true), 1.0)
    np.testing.assert_allclose(_r2(np.broadcast_to(true.mean(0), true.shape), true), 0.0, atol=1e-12)
    noisy = true + rng.normal(scale=0.5, size=true.shape)
    np.testing.assert_allclose(_r2(noisy, true), 1 - ((noisy - true) ** 2).sum(0) / ((true - true.mean(0)) ** 2).sum(0))
    assert np.isnan(_r2(true[:, :1], np.ones((200, 1))))[0]
    held = np.float32(1.0) + np.float32(1e-7) * rng.normal(size=(200, 1)).astype(np.float32)  # rounding only
    assert np.isnan(_r2(held + 0.1, held))[0]
    coord = np.array([[0.0, 0, 0], [0.05, 0, 0], [0.5, 0.5, 0.1], [1.0, 1.0, 1.0]])
    m = _object_masks(coord, np.zeros(4), ProbeConfig(boxes={"cube": (0.4, 0.4, 0, 0.6, 0.6, 0.2)}), (0, 3))
    assert m["hand"].tolist() == [True, True, False, False] and m["cube"].tolist() == [False, False, True, False]
    assert m["rest"].tolist() == [False, False, False, True]
    with pytest.raises(ValueError, match="min < max"):
        ProbeConfig(boxes={"bad": (1, 0, 0, 0, 1, 1)})
    with pytest.raises(ValueError, match="reserved"):
        ProbeConfig(boxes={"hand": (0, 0, 0, 1, 1, 1)})


def test_probe_figure_from_a_report(tmp_path):
    from PIL import Image

    from pointact.viz.probe import save_probe_figure

    report = {"frames": 10, "action_space": "x, y, gripper", "r2": [0.5, -0.2, None], "displace_m": 0.05,
              "r2_by_phase": {"phase_0": [0.1, 0.2, 0.3]},
              "objects": {"hand": {"saliency_share": 0.3, "point_share": 0.1, "ratio": 3.0,
                                   "displacement_change": [0.1, 0.2, 0.0]},
                          "rest": {"saliency_share": 0.7, "point_share": 0.9, "ratio": 0.78}}}
    path = save_probe_figure(report, tmp_path / "fig" / "probe.png")
    with Image.open(path) as im:  # three panels side by side
        assert im.format == "PNG" and im.size[0] > 2.5 * im.size[1]


@pytest.mark.slow  # builds a tiny PointACT (tiny Qwen2.5-VL): ~10 s alone, ~45 s on a loaded 2-core machine
def test_probe_on_a_tiny_checkpoint(tmp_path):
    import torch

    from pointact.cli.main import main
    from pointact.data import collate_samples
    from pointact.data.config import DataConfig
    from pointact.data.inference import InferencePolicy
    from pointact.data.processor import build_processor
    from pointact.data.store import EpisodeStore
    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig, make_policy
    from pointact.policy.normalize import compute_norm_stats
    from pointact.viz.probe import point_saliency
    from tests.train._store import write_tiny_store

    store = write_tiny_store(tmp_path / "s.zarr", lengths=(5, 6, 4))
    s = EpisodeStore(store)
    torch.manual_seed(0)
    pc = PointCloudConfig(cameras=("front", "side"), voxel_size_m=0.05, max_points=64)
    policy = make_policy(PointACTConfig.tiny(state_dim=4, action_dim=3, chunk_size=4, point_cloud=pc)).eval()
    policy.set_norm_stats({"state": compute_norm_stats(s.lowdim("state")),
                           "action": compute_norm_stats(s.lowdim("action"))})
    ckpt = tmp_path / "ckpt"
    InferencePolicy(policy, build_processor(policy.config, DataConfig(), s)).save_pretrained(ckpt)  # as training does
    out = tmp_path / "probe.json"
    assert main(["probe", str(ckpt), str(store), "--episodes", "1,2", "--object", "left=-1,-1,-1,0,1,1",
                 "--hand-radius", "0.1", "--json", str(out), "--plot", str(tmp_path / "probe.png")]) == 0
    assert (tmp_path / "probe.png").stat().st_size > 0
    rep = json.loads(out.read_text())
    assert rep["episodes"] == [1, 2] and rep["frames"] == 10 and len(rep["r2"]) == 3
    assert set(rep["r2_by_phase"]) <= {"phase_0", "phase_1", "phase_2"}
    obj = rep["objects"]
    assert set(obj) == {"hand", "left", "rest"}
    for o in obj.values():
        assert 0.0 <= o["saliency_share"] <= 1.0 and 0.0 <= o["point_share"] <= 1.0
    assert obj["left"]["point_share"] > 0.1 and all(v > 0 for v in obj["left"]["displacement_change"])
    # Saliency of a batch is each sample's own (the encoder is batch-invariant).
    chain = InferencePolicy.from_checkpoint(ckpt).preprocessor.transforms
    samples = [chain({k: v for k, v in s.get_frame(g).items()
                                  if k not in ("action", "episode_index", "frame_index")}, None) for g in (0, 7)]
    both = point_saliency(policy, collate_samples(samples))
    alone = point_saliency(policy, collate_samples(samples[1:]))
    np.testing.assert_allclose(both[len(samples[0]["coord"]):], alone, rtol=1e-3, atol=1e-6)
    assert both.min() >= 0 and both.sum() > 0
