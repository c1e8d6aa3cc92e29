"""The paper's real-robot runs as named experiments, trained a few steps on tiny data of their layout:
``so100_pointact`` (a LeRobot SO-100 dataset -> ``pointact import lerobot`` -> fine-tuned from a LIBERO
checkpoint, through a real ``pointact train --init_from`` process) and ``ur5_keypose_pointact``
(an RLBench-importer-layout UR5 keypose store -> fine-tuned from an ``rlbench10_pointact`` checkpoint).
Model sizes come down through command-line overrides only; the tiny Qwen2.5-VL stands in for the 3B."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image
from safetensors.torch import load_file

from pointact.data.store import EpisodeStore, EpisodeWriter, StoreMetadata
from pointact.geometry import look_at, make_intrinsics
from pointact.train.experiments import get_config, list_experiments

REPO = Path(__file__).resolve().parents[2]
H, W = 24, 32
K = make_intrinsics(30.0, 30.0, (W - 1) / 2, (H - 1) / 2).astype(np.float32)
T_WORLD_CAM = look_at(np.array([0.6, -0.5, 0.7]), np.zeros(3)).astype(np.float32)
LIFT_M = np.array([0.0, 0.0, 0.1])  # poses 10 cm above the table plane

# PointACT-L down to a few hundred thousand parameters, the 3B VLM to the tiny offline one: overrides only
TINY = [
    "--policy.ptv3.stride=2,2", "--policy.ptv3.enc_depths=1,1,1", "--policy.ptv3.enc_channels=16,32,64",
    "--policy.ptv3.enc_num_head=2,2,4", "--policy.ptv3.enc_patch_size=32,32,32", "--policy.ptv3.dec_depths=1,1",
    "--policy.ptv3.dec_channels=16,32", "--policy.ptv3.dec_num_head=2,2", "--policy.ptv3.dec_patch_size=32,32",
    "--policy.vlm_proj_dim=32", "--policy.head_hidden=32", "--policy.classification.hidden=32",
    "--policy.vlm.model_path=tiny", "--policy.vlm.image_size=28", "--policy.vlm.dtype=float32",
    "--policy.pretrained_ptv3_path=none", "--policy.point_cloud.voxel_size_m=0.05",
    "--policy.point_cloud.max_points=64",
    "--steps=2", "--global_batch_size=2", "--num_workers=0", "--logger=none", "--ckpt_every=2", "--log_every=1",
    "--schedule.warmup_steps=1", "--mixed_precision=no", "--cpu=true",
]


def _plane_depth(z_plane: float = 0.0) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T_WORLD_CAM[:3, :3].T
    s = (z_plane - T_WORLD_CAM[2, 3]) / rays[..., 2]
    return np.where(s > 0, s, 0.0).astype(np.float32)


def _rgbd_frame(cam: str, state: np.ndarray, rng: np.random.Generator, instruction: str) -> dict:
    return {"images": {cam: rng.integers(0, 256, (H, W, 3), dtype=np.uint8)}, "depths": {cam: _plane_depth()},
            "K_cam": {cam: K}, "T_world_cam": {cam: T_WORLD_CAM}, "state": state.astype(np.float32),
            "instruction": instruction}


def _pose_state(rng: np.random.Generator) -> np.ndarray:
    """``[x, y, z, qx, qy, qz, qw, open]``: an end-effector pose above the table (the RLBench / UR5 state)."""
    q = rng.normal(size=4)
    return np.concatenate([rng.uniform(-0.15, 0.15, 3) + LIFT_M, q / np.linalg.norm(q), [1.0]])


def _keypose(rng: np.random.Generator) -> np.ndarray:
    """``[x, y, z, euler xyz, open]``: the next keypose (the classification head's layout)."""
    return np.concatenate([rng.uniform(-0.15, 0.15, 3) + LIFT_M, rng.uniform(-3, 3, 3), [0.0]])


def _write_store(path: Path, env: str, cam: str, state_fn, action_fn, lengths=(3, 3), seed=0) -> str:
    rng = np.random.default_rng(seed)
    with EpisodeWriter(path, StoreMetadata(fps=10, env=env, depth_unit="mm")) as w:
        for e, n in enumerate(lengths):
            frames = [_rgbd_frame(cam, state_fn(rng), rng, f"task {e}") for _ in range(n)]
            w.add_episode(frames, np.stack([action_fn(rng) for _ in range(n)]).astype(np.float32), f"task {e}",
                          success=True, task=f"task{e}", seed=e)
    return str(path)


def _png(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def write_so100_lerobot(root: Path, lengths=(4, 3), fps=30) -> Path:
    """A LeRobot v2.1 SO-100 dataset: 6 joint positions as state and action, a front RGB-D camera (PNG frames,
    depth in millimetres), the on-disk layout of ``lerobot`` (meta/*.json(l) + per-episode parquet)."""
    joints = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
    features = {
        "observation.state": {"dtype": "float32", "shape": [6], "names": joints},
        "action": {"dtype": "float32", "shape": [6], "names": joints},
        "observation.images.front": {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]},
        "observation.images.front_depth": {"dtype": "image", "shape": [H, W, 1],
                                           "names": ["height", "width", "channels"]},
        **{k: {"dtype": "int64", "shape": [1]} for k in ("frame_index", "episode_index", "index", "task_index")},
        "timestamp": {"dtype": "float32", "shape": [1]},
    }
    tasks = ["put the banana in the plate", "open the microwave"]
    info = {"codebase_version": "v2.1", "robot_type": "so100", "fps": fps, "chunks_size": 1000,
            "total_episodes": len(lengths), "total_frames": sum(lengths),
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": features}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text("\n".join(json.dumps({"task_index": i, "task": t})
                                                        for i, t in enumerate(tasks)))
    (root / "meta" / "episodes.jsonl").write_text("\n".join(
        json.dumps({"episode_index": e, "tasks": [tasks[e]], "length": n}) for e, n in enumerate(lengths)))
    rng = np.random.default_rng(0)
    img = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    depth_mm = np.round(_plane_depth() * 1000).astype(np.uint16)
    g0 = 0
    for e, n in enumerate(lengths):
        angles = np.cumsum(rng.normal(0, 2.0, (n + 1, 6)), 0).astype(np.float32)  # degrees, absolute
        table = pa.table({
            "observation.state": pa.array(angles[:-1].tolist(), pa.list_(pa.float32())),
            "action": pa.array(angles[1:].tolist(), pa.list_(pa.float32())),
            "observation.images.front": pa.array(
                [{"bytes": _png(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)), "path": None} for _ in range(n)], img),
            "observation.images.front_depth": pa.array([{"bytes": _png(depth_mm), "path": None}] * n, img),
            "timestamp": pa.array(np.arange(n) / fps, pa.float32()),
            "frame_index": pa.array(np.arange(n), pa.int64()),
            "episode_index": pa.array(np.full(n, e), pa.int64()),
            "index": pa.array(np.arange(g0, g0 + n), pa.int64()),
            "task_index": pa.array(np.full(n, e), pa.int64()),
        })
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        g0 += n
    return root


def _train(name: str, args: list[str]):
    from pointact.train.trainer import train

    return train(get_config(name, args), progress=False)


def _assert_expert_kept(report: dict, source: Path, tuned: Path, reinit_groups: set[str]) -> None:
    src = load_file(str(source / "model.safetensors"))
    out = load_file(str(tuned / "model.safetensors"))
    expert = [k for k in report["kept"] if k.startswith("expert.") and not k.startswith(("expert.state_mlp",
                                                                                          "expert.chunk_embed"))]
    assert len(expert) > 50
    for key in expert:  # two AdamW steps at lr <= 5e-5 from the checkpoint's tensor, not a fresh init
        assert (out[key].float() - src[key].float()).abs().max() < 1e-3, key
    for group in ("state", "action"):
        assert (report["groups"][group] == "kept") is (group not in reinit_groups), report["groups"]


def test_the_robot_experiments_are_listed_and_start_from_simulation_checkpoints():
    names = {e.name for e in list_experiments()}
    assert {"so100_pointact", "ur5_keypose_pointact"} <= names
    proc = subprocess.run([sys.executable, "-m", "pointact.cli.main", "train", "--list"], cwd=REPO, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO / "src")})
    assert proc.returncode == 0 and "so100_pointact" in proc.stdout and "ur5_keypose_pointact" in proc.stdout
    so100, ur5 = get_config("so100_pointact"), get_config("ur5_keypose_pointact")
    libero, rlbench = get_config("libero_long_pointact"), get_config("rlbench10_pointact")
    p = so100.policy
    assert (p.state_dim, p.action_dim, p.chunk_size, p.head) == (6, 6, 16, "regression")
    assert so100.init_from.startswith("outputs/libero_long_pointact/") and so100.data.root == "data/so100"
    assert so100.data.augment.max_yaw_rad == 0 and so100.data.augment.augments_images  # joints: no scene rotation
    q = ur5.policy
    assert (q.state_dim, q.action_dim, q.chunk_size, q.head) == (8, 7, 1, "classification")
    assert ur5.init_from.startswith("outputs/rlbench10_pointact/") and ur5.data.root == "data/ur5"
    assert ur5.data.layout == rlbench.data.layout
    # the expert of each is its source run's: same widths, point features, VLM
    for tuned, source in ((p, libero.policy), (q, rlbench.policy)):
        assert tuned.ptv3 == source.ptv3 and tuned.vlm == source.vlm and tuned.vlm_proj_dim == source.vlm_proj_dim
        assert tuned.point_cloud.features == source.point_cloud.features == "xyz_rgb_normal"
        assert tuned.cross_attn_points is source.cross_attn_points is False


@pytest.fixture(scope="module")
def libero_checkpoint(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("libero")
    store = _write_store(root / "libero.zarr", "libero", "agentview",
                         lambda r: np.concatenate([r.uniform(-0.2, 0.2, 6), [0.04, -0.04]]),
                         lambda r: np.concatenate([r.uniform(-1, 1, 6), [-1.0]]))
    # another seed than the fine-tuning runs': a fresh init of the expert would be far from the checkpoint's
    result = _train("libero_spatial_pointact", [*TINY, f"--data.root={store}", f"--output_dir={root / 'run'}",
                                                "--seed=1"])
    return Path(result.last_checkpoint)


def test_so100_fine_tunes_from_a_libero_checkpoint_on_an_imported_lerobot_dataset(libero_checkpoint, tmp_path):
    from pointact.data.lerobot import import_lerobot

    src = write_so100_lerobot(tmp_path / "so100_lerobot")
    store = tmp_path / "so100.zarr"
    # the depth image carries no LeRobot depth flag (a plain image feature): named, as --depth-key does
    out = import_lerobot(src, store, intrinsics={"front": K}, extrinsics={"front": T_WORLD_CAM},
                         depth_keys={"front": "observation.images.front_depth"})
    assert out["cameras"] == ["front"] and out["depth_cameras"] == ["front"]
    meta = EpisodeStore(store).metadata
    assert (meta.state_dim, meta.action_dim, meta.env) == (6, 6, "so100")
    run = tmp_path / "so100_run"
    args = [*TINY, f"--data.root={store}", f"--output_dir={run}", f"--init_from={libero_checkpoint}",
            # the tiny plane scene lies outside the tabletop box of the real robot
            "--policy.point_cloud.workspace_min=-1,-1,-0.1", "--policy.point_cloud.workspace_max=1,1,0.5",
            "--policy.point_cloud.max_depth_m=5"]
    proc = subprocess.run([sys.executable, "-m", "pointact.cli.main", "train", "so100_pointact", *args, "--no-progress"],
                          cwd=REPO, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(REPO / "src"), "TOKENIZERS_PARALLELISM": "false"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((run / "init_from.json").read_text())
    assert "state_dim: 8 -> 6" in report["groups"]["state"] and "action_dim: 7 -> 6" in report["groups"]["action"]
    _assert_expert_kept(report, libero_checkpoint, run / "checkpoints" / "last", {"state", "action"})
    saved = json.loads((run / "checkpoints" / "last" / "config.json").read_text())
    assert (saved["state_dim"], saved["action_dim"], saved["chunk_size"]) == (6, 6, 16)


def test_ur5_keyposes_fine_tune_from_an_rlbench_checkpoint(tmp_path):
    store = _write_store(tmp_path / "rlbench.zarr", "rlbench", "front", _pose_state, _keypose, seed=1)
    box = ["--policy.point_cloud.workspace_min=-1,-1,-0.1", "--policy.point_cloud.workspace_max=1,1,0.5"]
    source = Path(_train("rlbench10_pointact", [*TINY, *box, f"--data.root={store}", "--seed=1",
                                                f"--output_dir={tmp_path / 'rlbench_run'}"]).last_checkpoint)
    ur5 = _write_store(tmp_path / "ur5.zarr", "ur5", "front", _pose_state, _keypose, lengths=(2, 4), seed=2)
    run = tmp_path / "ur5_run"
    result = _train("ur5_keypose_pointact", [*TINY, *box, f"--data.root={ur5}", f"--output_dir={run}",
                                             f"--init_from={source}"])
    assert result.step == 2
    report = json.loads((run / "init_from.json").read_text())
    _assert_expert_kept(report, source, Path(result.last_checkpoint), set())  # same state, action, head: all kept
    assert all(k.startswith(("state_normalizer.", "action_normalizer.", "feat_normalizer."))
               for k in report["reinitialised"])
    from pointact.data.inference import InferencePolicy

    model = InferencePolicy.from_checkpoint(result.last_checkpoint)
    frame = EpisodeStore(ur5).get_frame(0)
    pose = model.predict([frame])
    assert pose.shape == (1, 1, 7) and np.isfinite(pose).all()
