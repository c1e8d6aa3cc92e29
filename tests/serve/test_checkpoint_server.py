"""`pointact serve CHECKPOINT` on a real tiny checkpoint: served chunks equal in-process predictions,
and a closed-loop Meta-World rollout through the client (the checkpoint has Meta-World's
cameras, 4-D state and 4-D actions)."""

from __future__ import annotations

import numpy as np
import pytest

from pointact.client import ActionChunkBroker, ServerError, WebsocketClientPolicy
from pointact.data.config import DataConfig
from pointact.data.inference import InferencePolicy
from pointact.data.processor import build_processor, load_processor, write_processor
from pointact.serve import validate_observation
from pointact.serve.process import ServerProcess, python_module_argv
from tests.conftest import REPO_ROOT
from tests.serve.tiny_policy import make_observation

CAMERAS = ("corner4", "topview")  # MetaWorldEnv's default cameras
S = A = 4  # Meta-World: hand xyz + gripper; dx, dy, dz, gripper
ACTION_MEAN = -20.0  # far from 0: a chunk left in normalised units (~N(0, 1)) is told apart


def _obs(rng: np.random.Generator, **kw) -> dict:
    return make_observation(rng, cameras=CAMERAS, state_dim=S, **kw)


def _tiny_config(kind: str):
    from pointact.geometry import PointCloudConfig
    from pointact.policy import Gr00tConfig, PointACTConfig

    cloud = PointCloudConfig(cameras=CAMERAS, voxel_size_m=0.02, max_points=256)
    if kind == "pointact":
        return PointACTConfig.tiny(state_dim=S, action_dim=A, point_cloud=cloud)
    return Gr00tConfig.tiny(state_dim=S, action_dim=A, point_cloud=cloud)


@pytest.fixture(scope="module", params=["pointact", pytest.param("gr00t", marks=pytest.mark.slow)])
def served(request, tmp_path_factory):
    """(server process on a saved tiny checkpoint, the saved policy in this process)."""
    import torch

    from pointact.policy import make_policy
    from pointact.policy.normalize import compute_norm_stats

    torch.manual_seed(0)
    policy = make_policy(_tiny_config(request.param)).eval()
    rng = np.random.default_rng(0)
    policy.set_norm_stats({
        "state": compute_norm_stats(rng.normal(1.0, 2.0, (64, S))),
        "action": compute_norm_stats(rng.normal(ACTION_MEAN, 3.0, (64, A))),
    })
    directory = tmp_path_factory.mktemp(f"ckpt-{request.param}")
    policy.save_pretrained(directory)
    write_processor(directory, build_processor(policy.config, DataConfig(vlm_cameras=CAMERAS)))  # as training does
    argv = python_module_argv("pointact.cli.main", "serve", str(directory), "--port", "0", "--threads", "1")
    srv = ServerProcess(argv, ready_timeout_s=120, cwd=REPO_ROOT).start(wait=False)
    try:
        yield srv, policy, directory
        assert srv.alive(), srv.log()
    finally:
        srv.__exit__(None, None, None)


def _runner(policy, directory):
    from pointact.serve.policy_runner import PolicyCheckpointRunner

    return PolicyCheckpointRunner(InferencePolicy(policy, load_processor(directory, policy.config)))


def test_served_chunks_equal_in_process_predict_action_chunk(served):
    srv, policy, directory = served
    runner = _runner(policy, directory)
    rng = np.random.default_rng(1)
    observations = [_obs(rng, use_points=use_points) for use_points in (False, True)]
    # expectations first: the server loads the checkpoint meanwhile
    batches = [runner.make_batch(validate_observation(o, runner.spec)) for o in observations]
    expected = [policy.predict_action_chunk(b)[0].numpy() for b in batches]
    import torch

    with torch.no_grad():  # the network's own output, in normalised units
        normalised = [policy.predict_normalized(policy.build_context(b))[0].numpy() for b in batches]
    scale, shift = policy.action_normalizer.scale.numpy(), policy.action_normalizer.shift.numpy()
    assert np.abs(shift - ACTION_MEAN).max() < 1.5 and np.abs(scale - 3.0).max() < 1.0
    with WebsocketClientPolicy("127.0.0.1", srv.wait_ready().port, wait_timeout_s=10) as client:
        meta = client.get_server_metadata()
        assert (meta["action_dim"], meta["chunk_size"]) == (A, policy.config.chunk_size)
        assert meta["processor"] == runner.processor.to_dict()
        assert meta["observation_schema"]["images"]["cameras"] == list(CAMERAS)
        assert meta["policy_type"] == policy.config.policy_type
        for obs, want, raw in zip(observations, expected, normalised):
            reply = client.infer(obs, timeout_s=60)
            assert reply["actions"].shape == (policy.config.chunk_size, A)
            np.testing.assert_allclose(reply["actions"], want, rtol=1e-4, atol=1e-5)
            # robot units: the served chunk is the network output times the action std plus the action mean
            np.testing.assert_allclose(reply["actions"], raw * scale + shift, rtol=1e-4, atol=1e-4)
            assert np.abs(reply["actions"] - raw).min() > 5.0, "the served chunk is in normalised units"
            assert {"preprocess_ms", "predict_ms"} <= set(reply["policy_timing"])

        broker = ActionChunkBroker(client, replan_every=meta["n_action_steps"])
        steps = [broker.infer(_obs(rng))["actions"] for _ in range(2 * meta["n_action_steps"])]
        assert all(s.shape == (A,) for s in steps)


def test_wrong_state_size_is_named(served):
    srv, _, _ = served
    obs = _obs(np.random.default_rng(2))
    obs["state"] = np.zeros(S + 2, np.float32)
    with WebsocketClientPolicy("127.0.0.1", srv.wait_ready().port, wait_timeout_s=10) as client, pytest.raises(
        ServerError, match=rf"obs\['state'\] must have shape \({S},\)"
    ):
        client.infer(obs)


@pytest.mark.sim
def test_metaworld_closed_loop_through_the_server(served):
    pytest.importorskip("metaworld", reason="needs the sim extra: pip install 'pointact[sim]'")
    from pointact.client.runtime import run_episode
    from pointact.envs.metaworld import MetaWorldEnv

    srv, policy, directory = served
    env = MetaWorldEnv(task="reach", max_episode_steps=6)
    try:
        with WebsocketClientPolicy("127.0.0.1", srv.wait_ready().port, wait_timeout_s=10) as client:
            result = run_episode(client, env, seed=3, max_steps=6, replan_every=policy.config.n_action_steps)
        assert result["steps"] == 6 and result["requests"] == 6 // policy.config.n_action_steps
        assert result["actions"].shape == (6, A) and np.isfinite(result["actions"]).all()
        # the first chunk is what the policy predicts in-process for the first frame
        obs, _ = env.reset(seed=3)
        runner = _runner(policy, directory)
        batch = runner.make_batch(validate_observation(obs, runner.spec))
        first = policy.predict_action_chunk(batch)[0].numpy()
        np.testing.assert_allclose(result["actions"][:2], first[:2], rtol=1e-4, atol=1e-5)
    finally:
        env.close()


def test_missing_camera_is_named_with_the_checkpoints_cameras(served):
    srv, _, _ = served
    obs = _obs(np.random.default_rng(4))
    del obs["images"]["topview"]
    with WebsocketClientPolicy("127.0.0.1", srv.wait_ready().port, wait_timeout_s=10) as client, pytest.raises(
        ServerError, match=r"missing cameras \['topview'\].*this policy needs \['corner4', 'topview'\]"
    ):
        client.infer(obs)


def test_checkpoint_without_processor_is_refused_with_how_to_write_one(served, tmp_path):
    """No processor.json: the observation chain is unknown; the error gives the call that writes it,
    and the checkpoint loads once it ran."""
    import shutil

    from pointact.policy.processor import ProcessorConfig

    _, policy, directory = served
    ckpt = tmp_path / "ckpt"
    shutil.copytree(directory, ckpt)
    (ckpt / "processor.json").unlink()
    with pytest.raises(ValueError, match=r"processor.json is missing.*write_processor\(.*build_processor\("
                                         r"policy_config, data_config"):
        InferencePolicy.from_checkpoint(ckpt)
    write_processor(ckpt, build_processor(policy.config, DataConfig(vlm_cameras=CAMERAS)))
    assert InferencePolicy.from_checkpoint(ckpt).processor == ProcessorConfig.read(directory)


def test_processor_that_disagrees_with_the_policy_is_refused(served, tmp_path):
    import json
    import shutil

    from pointact.policy.processor import ProcessorMismatchError

    _, policy, directory = served
    ckpt = tmp_path / "ckpt"
    shutil.copytree(directory, ckpt)
    d = json.loads((ckpt / "processor.json").read_text())
    d["chunk_size"] = policy.config.chunk_size + 4
    d["n_action_steps"] = 1
    (ckpt / "processor.json").write_text(json.dumps(d))
    want = rf"chunk_size: processor.json has {policy.config.chunk_size + 4}, config.json has {policy.config.chunk_size}"
    with pytest.raises(ProcessorMismatchError, match=want):
        InferencePolicy.from_checkpoint(ckpt)


def _far_depth(o: dict) -> None:
    for cam in CAMERAS:  # metres (below the millimetre heuristic), all beyond the recipe's max_depth_m (10 m): no point survives
        o["depths"][cam] = np.full_like(o["depths"][cam], 15.0)


def _km_points(o: dict) -> None:
    o["points"][:, :3] *= 1000.0  # a cloud spread over a kilometre (|xyz| within the schema's bound)


def _depth_in_millimetres(o: dict) -> None:
    o["depths"][CAMERAS[0]] = o["depths"][CAMERAS[0]] * 1000.0  # a RealSense's raw z16 values given as metres


def _intrinsics_of_640x480(o: dict) -> None:
    from pointact.geometry import make_intrinsics

    o["K_cam"][CAMERAS[0]] = make_intrinsics(600.0, 600.0, 319.5, 239.5)  # the device's K, the image resized


def _reflected_pose(o: dict) -> None:
    T = np.array(o["T_world_cam"][CAMERAS[0]], np.float32)
    T[:3, 2] *= -1  # z axis flipped alone (det R = -1): camera axes left unconverted
    o["T_world_cam"][CAMERAS[0]] = T


@pytest.mark.parametrize(
    ("use_points", "mutate", "message"),
    [(True, _km_points, "more than 65535 grid cells"), (False, _far_depth, "point cloud is empty"),
     # the three camera mistakes of docs/real_depth.md, each answered with its fix
     (False, _depth_in_millimetres, r"look like millimetres.*depth_to_metres\(depth, 'mm'\)"),
     (False, _intrinsics_of_640x480, r"480x640.*scale_intrinsics"),
     (False, _reflected_pose, r"reflection.*diag\(1, -1, -1\)")],
    ids=["points-over-a-km", "no-point-survives-the-recipe", "depth-in-mm", "K-of-another-size", "reflected-pose"],
)
def test_observations_the_model_cannot_take_are_invalid_requests(served, use_points, mutate, message):
    """What only the checkpoint's recipe rejects still gets the "invalid request" answer (1007), not a
    traceback and close 1011; the server keeps serving."""
    srv, policy, _ = served
    if not policy.config.uses_points:
        pytest.skip("this checkpoint reads no point cloud (GR00T(arch) without points)")
    rng = np.random.default_rng(4)
    bad = _obs(rng, use_points=use_points)
    mutate(bad)
    with WebsocketClientPolicy("127.0.0.1", srv.wait_ready().port, wait_timeout_s=10) as client:
        with pytest.raises(ServerError, match=message) as info:
            client.infer(bad, timeout_s=60)
        assert "invalid request" in str(info.value) and "Traceback" not in str(info.value)
    with WebsocketClientPolicy("127.0.0.1", srv.port, wait_timeout_s=10) as client:
        chunk = client.get_server_metadata()["chunk_size"]
        assert client.infer(_obs(rng), timeout_s=60)["actions"].shape == (chunk, A)
