"""The real ``openpi-client`` (its PyPI release) against ``pointact serve``.

openpi-client pins ``numpy < 2`` (we use numpy 2), so it runs in the cached side environment
``.venv-openpi/`` (``tests/side_envs.py``: built on first use, reused while its stamp matches; the test
skips only when PyPI cannot be reached).
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from pointact.serve import validate_observation
from pointact.serve.process import ServerProcess, python_module_argv
from tests.conftest import REPO_ROOT, TESTS_DIR
from tests.serve.tiny_policy import make_observation
from tests.side_envs import OPENPI_ENV, side_python

CLIENT_SCRIPT = TESTS_DIR / "serve" / "_openpi_client_script.py"
CAMERAS = ("corner4", "topview")
S = A = 4


@pytest.fixture(scope="module")
def openpi_env():
    return side_python(OPENPI_ENV)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    import torch

    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig, make_policy
    from pointact.policy.normalize import compute_norm_stats

    torch.manual_seed(0)
    cloud = PointCloudConfig(cameras=CAMERAS, voxel_size_m=0.02, max_points=256)
    policy = make_policy(PointACTConfig.tiny(state_dim=S, action_dim=A, point_cloud=cloud)).eval()
    rng = np.random.default_rng(0)
    policy.set_norm_stats({"state": compute_norm_stats(rng.normal(1.0, 2.0, (64, S))),
                           "action": compute_norm_stats(rng.normal(-20.0, 3.0, (64, A)))})
    directory = tmp_path_factory.mktemp("openpi-ckpt")
    policy.save_pretrained(directory)
    argv = python_module_argv("pointact.cli.main", "serve", str(directory), "--port", "0", "--threads", "1")
    srv = ServerProcess(argv, ready_timeout_s=120, cwd=REPO_ROOT).start(wait=False)
    try:
        yield srv, policy
        assert srv.alive(), srv.log()
    finally:
        srv.__exit__(None, None, None)


def test_openpi_client_gets_metadata_actions_and_a_clear_error(openpi_env, served, tmp_path):
    from pointact.data.config import DataConfig
    from pointact.data.processor import CheckpointPolicy, build_processor
    from pointact.serve.policy_runner import PolicyCheckpointRunner

    srv, policy = served
    obs = make_observation(np.random.default_rng(1), cameras=CAMERAS, state_dim=S)
    runner = PolicyCheckpointRunner(CheckpointPolicy(policy, build_processor(policy.config, DataConfig(vlm_cameras=CAMERAS))))
    want = policy.predict_action_chunk(runner.make_batch(validate_observation(obs, runner.spec)))[0].numpy()
    flat = {"state": obs["state"]}
    for group in ("images", "depths", "K_cam", "T_world_cam"):
        flat.update({f"{group}/{cam}": v for cam, v in obs[group].items()})
    np.savez(tmp_path / "obs.npz", **flat)

    proc = subprocess.run([str(openpi_env), str(CLIENT_SCRIPT), str(srv.wait_ready().port), str(tmp_path / "obs.npz"),
                           obs["instruction"]], capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["numpy"].startswith("1."), "the client ran with numpy 2: not the openpi-client environment"
    meta = out["metadata"]
    assert (meta["action_dim"], meta["chunk_size"]) == (A, policy.config.chunk_size)
    assert meta["policy_type"] == policy.config.policy_type
    assert meta["pointact_extensions"] == ["reset"]  # advertised; openpi's client needs none of it
    actions = np.asarray(out["actions"])
    assert actions.shape == (policy.config.chunk_size, A) and out["actions_dtype"] == "float32"
    np.testing.assert_allclose(actions, want, rtol=1e-4, atol=1e-4)
    assert out["error"] is not None and "obs['state'] must have shape (4,)" in out["error"], out["error"]
