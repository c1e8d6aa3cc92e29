"""One inference chain per checkpoint: the batch of a real recorded frame is the same tensor by tensor
whether it is built (a) by the training dataset with augmentation off, (b) by ``pointact eval``'s path
or (c) by the server after a real websocket round trip; plus the processor's bad-input errors.

Meta-World: one expert episode recorded with the real simulator by ``collect_metaworld`` (two
cameras; the VLM reads one, the cloud is made from both, the case the server used to get wrong).
LIBERO: one frame of the real simulator written to a real episode store.
"""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest
import torch

from pointact.client import ServerError, WebsocketClientPolicy
from pointact.data import collate_samples
from pointact.data.config import AugmentConfig, DataConfig
from pointact.data.inference import InferencePolicy
from pointact.data.processor import write_processor
from pointact.serve import PolicyServer, ServerConfig
from pointact.serve.policy_runner import PolicyCheckpointRunner

pytestmark = pytest.mark.sim

BATCH_KEYS = ("coord", "feat", "offset", "state", "images", "instruction")


class _RecordingRunner(PolicyCheckpointRunner):
    """The real checkpoint runner, keeping every batch it built (what the policy was fed)."""

    def __init__(self, model):
        super().__init__(model)
        self.batches: list[dict] = []

    def make_batch(self, obs: dict) -> dict:
        batch = super().make_batch(obs)
        self.batches.append(batch)
        return batch


class _ThreadServer:
    """A real ``PolicyServer`` on an ephemeral port, its event loop in a background thread."""

    def __init__(self, runner):
        self.server = PolicyServer(runner, ServerConfig(port=0))
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self):
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        await self.server.serve(self._stop, lambda host, port: self._ready.set())

    def __enter__(self):
        self._thread.start()
        assert self._ready.wait(60), "the server did not start"
        return self.server.bound_port

    def __exit__(self, *exc):
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)


def assert_batches_equal(got: dict, want: dict, what: str) -> None:
    for key in BATCH_KEYS:
        assert (key in got) == (key in want), f"{what}: {key} in one batch only"
        if key not in want:
            continue
        a, b = got[key], want[key]
        if isinstance(b, torch.Tensor):
            assert a.dtype == b.dtype and a.shape == b.shape, f"{what}: {key} {a.dtype}{tuple(a.shape)} != {b.dtype}{tuple(b.shape)}"
            assert torch.equal(a, b), f"{what}: {key} differs (max |d| {(a.double() - b.double()).abs().max()})"
        elif key == "images":
            assert [[v.shape for v in s] for s in a] == [[v.shape for v in s] for s in b], f"{what}: image shapes"
            assert all(np.array_equal(x, y) for sa, sb in zip(a, b) for x, y in zip(sa, sb)), f"{what}: images differ"
        else:
            assert a == b, f"{what}: {key} {a!r} != {b!r}"


def _tiny_policy(state_dim: int, action_dim: int, point_cloud):
    from pointact.policy import PointACTConfig, make_policy
    from pointact.policy._tiny import tiny_ptv3_config
    from pointact.policy.normalize import compute_norm_stats
    from pointact.vlm.config import VLMConfig

    torch.manual_seed(0)
    cfg = PointACTConfig.tiny(ptv3=tiny_ptv3_config(in_channels=point_cloud.in_channels), point_cloud=point_cloud,
                              state_dim=state_dim, action_dim=action_dim, chunk_size=4, n_action_steps=2,
                              feat_norm="mean_std", vlm=VLMConfig(model_path="tiny", image_size=28, dtype="float32"))
    policy = make_policy(cfg).eval()
    rng = np.random.default_rng(0)
    policy.set_norm_stats({"state": compute_norm_stats(rng.normal(0, 1, (32, state_dim))),
                           "action": compute_norm_stats(rng.normal(0, 1, (32, action_dim))),
                           "feat": compute_norm_stats(rng.normal(0, 1, (32, point_cloud.in_channels)))})
    return policy


def _three_ways(policy, data: DataConfig, frames: list[int], live_obs: dict | None, ckpt):
    """Build every frame's batch (a) by the dataset, (b) by the eval path, (c) through the server; compare."""
    from pointact.data import make_dataset

    ds = make_dataset(data, train=False, policy_config=policy.config)  # the training dataset, augmentation off
    policy.save_pretrained(ckpt)
    write_processor(ckpt, ds.processor)  # what the trainer writes next to config.json
    want = [collate_samples([ds[i]]) for i in frames]
    raw = [ds.store.get_frame(int(ds.frames[i])) for i in frames]

    model = InferencePolicy.from_checkpoint(ckpt)  # what `pointact eval` and `pointact serve` load
    seen: list[dict] = []
    batch_fn = model.batch
    model.batch = lambda observations: seen.append(batch_fn(observations)) or seen[-1]
    model.reset(len(raw))  # the eval harness' ChunkActor: one batched call for every env that replans
    first_actions = model.select_action(raw)
    whole = seen[0]
    chunks = model.predict_batch(whole)
    np.testing.assert_array_equal(first_actions, chunks[:, 0])
    offsets = [0, *whole["offset"].tolist()]
    for j, (frame, w) in enumerate(zip(frames, want)):
        one = {k: whole[k][j : j + 1] for k in ("state", "images", "instruction")}
        one["coord"], one["feat"] = (whole[k][offsets[j] : offsets[j + 1]] for k in ("coord", "feat"))
        one["offset"] = torch.tensor([offsets[j + 1] - offsets[j]])
        assert_batches_equal(one, w, f"eval path, frame {frame}")
    if live_obs is not None:  # the simulator re-rendered at evaluation: the recorded first frame exactly
        assert_batches_equal(model.batch([live_obs]), want[0], "eval path on the live simulator")

    runner = _RecordingRunner(InferencePolicy.from_checkpoint(ckpt))
    with _ThreadServer(runner) as port, WebsocketClientPolicy("127.0.0.1", port, wait_timeout_s=10) as client:
        meta = client.get_server_metadata()
        assert meta["processor"] == ds.processor.to_dict()
        for frame, obs, w, chunk in zip(frames, raw, want, chunks):
            sent = {k: obs[k] for k in ("images", "depths", "K_cam", "T_world_cam", "state", "instruction")}
            reply = client.infer(sent, timeout_s=60)
            assert_batches_equal(runner.batches[-1], w, f"server, frame {frame}")
            np.testing.assert_allclose(reply["actions"], chunk, rtol=1e-5, atol=1e-6)
    return ds, model, raw


def test_metaworld_frames_batch_the_same_in_training_eval_and_serving(tmp_path):
    pytest.importorskip("metaworld", reason="needs the sim extra: pip install 'pointact[sim]'")
    from pointact.envs.metaworld import MetaWorldEnv, MetaWorldEnvConfig, metaworld_point_cloud_config
    from pointact.envs.metaworld.collect import collect_metaworld

    env_cfg = MetaWorldEnvConfig(task="reach", image_size=64, cameras=("corner4", "topview"))
    store = tmp_path / "episodes"
    collect_metaworld(["reach"], 1, store, workers=1, seed=0, env=env_cfg, progress=False)
    pc = metaworld_point_cloud_config(max_points=96, features="xyz_rgb_ee")  # cameras None: all with depth
    policy = _tiny_policy(4, 4, pc)
    data = DataConfig(root=str(store), vlm_cameras=("corner4",), augment=AugmentConfig(enabled=False))
    from pointact.data.store import EpisodeStore

    n = EpisodeStore(store).num_frames
    env = MetaWorldEnv(env_cfg)
    try:
        live, _ = env.reset(seed=int(EpisodeStore(store).episode(0)["seed"]))
    finally:
        env.close()
    ds, model, raw = _three_ways(policy, data, [0, n // 2, n - 1], live, tmp_path / "ckpt")

    p = ds.processor
    # the VLM reads corner4 only, the cloud was made from both cameras: the server must ask for both
    assert p.image_cameras == ("corner4",) and p.depth_cameras == ("corner4", "topview")
    assert p.camera_hw == {"corner4": (64, 64), "topview": (64, 64)} and p.image_size == 28
    runner = PolicyCheckpointRunner(model)
    assert runner.spec.depth_cameras == ("corner4", "topview") and runner.spec.image_cameras == ("corner4", "topview")
    # a client observation without a camera the processor needs: named, with the checkpoint's list
    obs = dict(raw[0], depths={"corner4": raw[0]["depths"]["corner4"]})
    with pytest.raises(ValueError, match=r"no obs\['depths'\]\['topview'\]; this checkpoint reads the cameras "
                                         r"\['corner4', 'topview'\]"):
        model.batch([obs])
    missing = r"obs\['depths'\] is missing cameras \['topview'\].*this policy needs \['corner4', 'topview'\]"
    with _ThreadServer(runner) as port, WebsocketClientPolicy("127.0.0.1", port, wait_timeout_s=10) as client, \
            pytest.raises(ServerError, match=missing):
        client.infer({k: obs[k] for k in ("images", "depths", "K_cam", "T_world_cam", "state", "instruction")})
    # the evaluation env must render what the processor reads
    with pytest.raises(ValueError, match=r"renders \['corner4'\]: add \['topview'\]"):
        p.check_render(("corner4",), 64, "the env")
    with pytest.raises(ValueError, match=r"trained on images of .* but the env renders 128x128"):
        p.check_render(("corner4", "topview"), 128, "the env")


def test_libero_frame_batches_the_same_in_training_eval_and_serving(tmp_path):
    pytest.importorskip("libero.libero", reason="needs the libero extra: pip install 'pointact[libero]'")
    from pointact.data.store import EpisodeWriter, StoreMetadata
    from pointact.envs.libero import LiberoEnv, LiberoEnvConfig, libero_point_cloud_config

    env = LiberoEnv(LiberoEnvConfig(suite="spatial", task_id=0, image_size=128))
    try:
        obs, _ = env.reset(seed=0)
    finally:
        env.close()
    store = tmp_path / "libero"
    meta = StoreMetadata(env="libero", cameras=["agentview"], has_depth=["agentview"], state_dim=8, action_dim=7,
                         image_hw={"agentview": [128, 128]})
    with EpisodeWriter(store, meta) as writer:
        writer.begin_episode(task="libero_spatial_0", instruction=obs["instruction"])
        writer.add_frame(obs, np.zeros(7, np.float32))
        writer.end_episode(success=False)
    pc = libero_point_cloud_config(max_points=128, features="xyz_rgb_normal", cameras=("agentview",))
    policy = _tiny_policy(8, 7, pc)
    data = DataConfig(root=str(store), augment=AugmentConfig(enabled=False))
    ds, _, _ = _three_ways(policy, data, [0], obs, tmp_path / "ckpt")
    p = ds.processor
    assert p.image_cameras == p.depth_cameras == ("agentview",) and p.image_size == 28
