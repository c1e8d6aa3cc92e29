"""`pointact viz`: a real rerun recording of a real store (and a saved tiny checkpoint), read back from the .rrd."""

from __future__ import annotations

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="the viewer extra: pip install 'pointact[viewer]'")
from rerun.chunk import RrdReader  # noqa: E402

from pointact.cli.main import main  # noqa: E402
from pointact.data.config import DataConfig  # noqa: E402
from pointact.data.inference import InferencePolicy  # noqa: E402
from pointact.data.processor import Preprocessor, build_processor  # noqa: E402
from pointact.data.store import EpisodeStore  # noqa: E402
from pointact.geometry import PointCloudConfig  # noqa: E402
from tests.train._store import write_tiny_store  # noqa: E402

PC = PointCloudConfig((-0.5, -0.5, -0.05), (0.5, 0.5, 0.3), voxel_size_m=0.05, max_points=64)


def _columns(path, entity: str, column: str) -> dict[int, object]:
    """``{frame: value}`` of one component column of ``entity`` in the recording ``path``."""
    out = {}
    for c in RrdReader(path).stream():
        if c.entity_path != entity:
            continue
        rb = c.to_record_batch()
        if column in rb.schema.names:
            for f, v in zip(rb.column("frame").to_pylist(), rb.column(column).to_pylist()):
                out[f] = v
    return out


def _bars(value) -> np.ndarray:
    """A logged BarChart's values (a tensor: ``{"shape", "names", "buffer"}``)."""
    return np.asarray(value[0]["buffer"], np.float32)


def test_dim_names_split_only_top_level_commas():
    from pointact.viz.rerun_viewer import dim_names

    assert dim_names("x, y, z, gripper [0, 1]", 4, "a") == ["x", "y", "z", "gripper [0, 1]"]
    # Meta-World's prose: 3 commas, 4 dimensions, but no list of names -> a0..a3 (not 4 fragments)
    mw = "hand xyz delta (1 = 1 cm, clipped to [-1, 1]) + gripper effort [-1 open, 1 close]"
    assert dim_names(mw, 4, "a") == ["a0", "a1", "a2", "a3"]
    assert dim_names("x,,z", 3, "s") == ["s0", "s1", "s2"]


def test_store_recording_holds_the_policy_cloud_and_chunks(tmp_path):
    store = write_tiny_store(tmp_path / "s.zarr", lengths=(4, 3))
    rrd = tmp_path / "out.rrd"
    from pointact.viz.rerun_viewer import ViewerConfig, record

    out = record(store, ViewerConfig(episodes=(0, 1), chunk_size=4, delta_scale_m=1.0), point_cloud=PC, save=rrd)
    assert out["frames"] == 7 and rrd.stat().st_size > 0
    s = EpisodeStore(store)
    data = DataConfig(point_cloud=PC, vlm_cameras=tuple(s.cameras), image_size=None, chunk_size=1, use_points=True)
    chain = Preprocessor(build_processor(None, data, s)).transforms
    positions = _columns(rrd, "/world/cloud", "Points3D:positions")
    assert sorted(positions) == list(range(7))
    for g in range(7):
        obs = {k: v for k, v in s.get_frame(g).items() if k not in ("action", "episode_index", "frame_index")}
        want = chain(obs, None)["coord"]
        np.testing.assert_allclose(np.asarray(positions[g], np.float32).reshape(-1, 3), want, atol=1e-6)
    # the demonstrated chunk of frame 5 (episode 1, t=1): actions 5, 6 (then the episode ends)
    demo = _columns(rrd, "/chunk/a0/demo", "BarChart:values")
    np.testing.assert_allclose(_bars(demo[5]), s.lowdim("action")[5:7, 0], atol=1e-6)
    assert set(_columns(rrd, "/state/s0", "Scalars:scalars")) == set(range(7))
    path = _columns(rrd, "/world/chunk/demo", "LineStrips3D:strips")
    first = np.asarray(path[0][0], np.float32).reshape(-1, 3)
    np.testing.assert_allclose(first[1], s.lowdim("state")[0, :3] + s.lowdim("action")[0, :3], atol=1e-6)
    assert _columns(rrd, "/world/cams/front/rgb", "Image:buffer")
    assert len(list(RrdReader(rrd).blueprints())) == 1  # the recording opens with its own layout
    # absolute targets (keyframe policies): the chunk's xyz drawn as they are
    record(store, ViewerConfig(episodes=(0,), chunk_size=2, absolute_xyz=True, images=False), point_cloud=PC,
           save=tmp_path / "abs.rrd")
    targets = _columns(tmp_path / "abs.rrd", "/world/chunk/demo_targets", "Points3D:positions")
    np.testing.assert_allclose(np.asarray(targets[1], np.float32).reshape(-1, 3), s.lowdim("action")[1:3, :3],
                               atol=1e-6)


@pytest.mark.slow  # builds a tiny PointACT (tiny Qwen2.5-VL): ~10 s alone, ~45 s on a loaded 2-core machine
def test_checkpoint_recording_draws_the_predicted_chunk(tmp_path):
    import torch

    from pointact.policy import PointACTConfig, make_policy
    from pointact.policy.normalize import compute_norm_stats

    store = write_tiny_store(tmp_path / "s.zarr", lengths=(3,))
    torch.manual_seed(0)
    policy = make_policy(PointACTConfig.tiny(state_dim=4, action_dim=3, chunk_size=4,
                                             point_cloud=PointCloudConfig(cameras=("front", "side"),
                                                                          voxel_size_m=0.05, max_points=64))).eval()
    s = EpisodeStore(store)
    policy.set_norm_stats({"state": compute_norm_stats(s.lowdim("state")),
                           "action": compute_norm_stats(s.lowdim("action"))})
    ckpt = tmp_path / "ckpt"
    InferencePolicy(policy, build_processor(policy.config, DataConfig(), s)).save_pretrained(ckpt)  # as training does
    rrd = tmp_path / "pred.rrd"
    assert main(["viz", str(ckpt), "--store", str(store), "--save", str(rrd), "--delta-scale", "1", "--saliency"]) == 0
    pred = _columns(rrd, "/chunk/a1/pred", "BarChart:values")
    assert sorted(pred) == [0, 1, 2]
    model = InferencePolicy.from_checkpoint(ckpt)  # what eval and serve run
    obs = {k: v for k, v in s.get_frame(1).items() if k not in ("action", "episode_index", "frame_index")}
    want = model.predict([obs])[0]
    np.testing.assert_allclose(_bars(pred[1]), want[:, 1], rtol=1e-4, atol=1e-5)
    assert _columns(rrd, "/world/chunk/pred", "LineStrips3D:strips")
    sal = _columns(rrd, "/world/cloud_saliency", "saliency")
    assert sorted(sal) == [0, 1, 2] and min(np.min(v) for v in sal.values()) >= 0
    # a checkpoint needs the store to play; a recording needs somewhere to go
    assert main(["viz", str(ckpt), "--save", str(rrd)]) == 1
    assert main(["viz", str(store)]) == 1
