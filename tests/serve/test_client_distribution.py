"""``pip install ./packages/pointact-client`` into a fresh virtual environment (no torch, no pointact),
then that client talks to a real ``pointact serve`` process on a tiny PointACT checkpoint.

The environment is built once per version of the package's sources and kept in pytest's cache
(``.pytest_cache/d/pointact-client-venv``): the first run takes ~30 s (venv + pip), reruns seconds.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from pointact.serve.process import ServerProcess, python_module_argv
from tests.conftest import REPO_ROOT
from tests.serve.tiny_policy import save_checkpoint

PACKAGE = Path(REPO_ROOT) / "packages" / "pointact-client"


def _clean_env() -> dict[str, str]:
    """This environment without PYTHONPATH (which may point at pointact's sources)."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}


def _source_key() -> str:
    digest = hashlib.sha256()
    for path in sorted([PACKAGE / "pyproject.toml", *PACKAGE.glob("src/**/*.py")]):
        digest.update(path.relative_to(PACKAGE).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


@pytest.fixture(scope="module")
def client_python(request) -> Path:
    """Python of a fresh venv holding only pointact-client and its three dependencies."""
    cache = Path(request.config.cache.mkdir("pointact-client-venv"))
    key = _source_key()
    venv = cache / key
    python = venv / "bin" / "python"
    if not (venv / "installed").is_file():
        for old in cache.iterdir():  # other source versions
            shutil.rmtree(old, ignore_errors=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300, env=_clean_env())
        res = subprocess.run([str(python), "-m", "pip", "install", "-q", str(PACKAGE)],
                             capture_output=True, text=True, timeout=600, env=_clean_env())
        assert res.returncode == 0, f"pip install ./packages/pointact-client failed:\n{res.stderr[-3000:]}"
        (venv / "installed").write_text(key)
    return python


def test_the_fresh_environment_has_the_client_and_no_torch(client_python):
    res = subprocess.run([str(client_python), "-m", "pip", "list", "--format=freeze"], capture_output=True, text=True,
                         timeout=120, env=_clean_env())
    names = {line.split("==")[0].lower() for line in res.stdout.split()}
    assert {"pointact-client", "numpy", "msgpack", "websockets"} <= names
    assert not names & {"torch", "pointact"}, names
    probe = "import importlib.util as u, pointact_client; print(u.find_spec('torch'), u.find_spec('pointact'))"
    res = subprocess.run([str(client_python), "-c", probe], capture_output=True, text=True, timeout=60,
                         env=_clean_env(), cwd=client_python.parent)
    assert res.returncode == 0 and res.stdout.split() == ["None", "None"], res.stdout + res.stderr


CLIENT_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    from pointact_client import WebsocketClientPolicy

    port, out = int(sys.argv[1]), sys.argv[2]
    policy = WebsocketClientPolicy("127.0.0.1", port, wait_timeout_s=120)
    meta = policy.get_server_metadata()
    rng = np.random.default_rng(0)
    cams = meta["observation_schema"]["images"]["cameras"]
    obs = {"images": {c: rng.integers(0, 256, (32, 40, 3), dtype=np.uint8) for c in cams},
           "points": rng.random((300, 6), dtype=np.float32),
           "state": rng.normal(size=meta["action_dim"]).astype(np.float32),  # state_dim = action_dim = 4 here
           "instruction": "close the drawer"}
    policy.reset()
    reply = policy.infer({**obs, "request_id": "r-1"})
    assert reply["request_id"] == "r-1", reply.keys()  # echoed: what async execution relies on
    np.save(out, reply["actions"])
    print(meta["policy_type"], reply["actions"].shape, sorted(reply["server_timing"]))
    policy.close()
""")


def test_the_installed_client_talks_to_a_real_server(client_python, tmp_path):
    import torch

    from pointact.client import AsyncChunkBroker, AsyncConfig, WebsocketClientPolicy
    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig, make_policy

    torch.manual_seed(0)
    cfg = PointACTConfig.tiny(state_dim=4, action_dim=4, point_cloud=PointCloudConfig(cameras=("corner4",)))
    ckpt = save_checkpoint(make_policy(cfg), tmp_path / "ckpt")
    argv = python_module_argv("pointact.cli.main", "serve", str(ckpt), "--port", "0", "--threads", "1")
    with ServerProcess(argv, ready_timeout_s=120, cwd=REPO_ROOT) as srv:
        script = tmp_path / "client.py"
        script.write_text(CLIENT_SCRIPT)
        res = subprocess.run([str(client_python), str(script), str(srv.port), str(tmp_path / "a.npy")],
                             capture_output=True, text=True, timeout=180, cwd=tmp_path, env=_clean_env())
        assert res.returncode == 0, res.stdout + res.stderr + srv.log()
        assert res.stdout.split()[0] == "pointact" and "infer_ms" in res.stdout
        standalone = np.load(tmp_path / "a.npy")
        assert standalone.shape == (cfg.chunk_size, 4) and np.isfinite(standalone).all()

        # the in-tree pointact.client (the same code) gets the same chunk for the same observation
        with WebsocketClientPolicy("127.0.0.1", srv.port) as policy:
            meta = policy.get_server_metadata()
            rng = np.random.default_rng(0)
            cams = meta["observation_schema"]["images"]["cameras"]
            obs = {"images": {c: rng.integers(0, 256, (32, 40, 3), dtype=np.uint8) for c in cams},
                   "points": rng.random((300, 6), dtype=np.float32),
                   "state": rng.normal(size=4).astype(np.float32), "instruction": "close the drawer"}
            np.testing.assert_array_equal(policy.infer(obs)["actions"], standalone)

            # asynchronous execution: the reply to a request abandoned on reset is told apart by its
            # request_id and never executed; the action executed is the new observation's
            other = {**obs, "state": obs["state"] + 1.0}
            broker = AsyncChunkBroker(policy, AsyncConfig(request_at=0))
            assert broker.infer(obs)["request_id"] == 1  # request 2 (same obs) goes out at once
            broker.reset()
            out = broker.infer(other)
            broker.close()
            assert out["request_id"] == 3 and broker.stats["discarded_mismatched"] == 1
            np.testing.assert_array_equal(out["actions"], policy.infer(other)["actions"][0])
