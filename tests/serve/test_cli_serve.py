"""`pointact serve` through its real entry point: refused options (exit 2), broken checkpoints (exit 1,
one line naming the file), and the limits it passes to the server (idle timeout, pixels per request)."""

from __future__ import annotations

import json
import os
import subprocess
import time

import numpy as np
import pytest
import websockets.sync.client

from pointact.client import packb, unpackb
from pointact.serve.process import ServerProcess, python_module_argv
from tests.conftest import REPO_ROOT
from tests.serve.tiny_policy import make_observation, save_checkpoint

CAMERAS = ("corner4", "topview")
S = A = 4


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A saved tiny PointACT checkpoint (random weights)."""
    import torch

    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig, make_policy

    torch.manual_seed(0)
    cloud = PointCloudConfig(cameras=CAMERAS, voxel_size_m=0.02, max_points=256)
    policy = make_policy(PointACTConfig.tiny(state_dim=S, action_dim=A, point_cloud=cloud))
    directory = tmp_path_factory.mktemp("ckpt")
    return save_checkpoint(policy, directory)


def _serve_in_process(capsys, monkeypatch, *args: str, env: dict[str, str] | None = None) -> tuple[int, str]:
    """``pointact.cli.main.main(["serve", ...])`` in this process (for commands that must not start
    serving): ``(exit code, stderr)``."""
    from pointact.cli.main import main

    monkeypatch.delenv("POINTACT_API_KEY", raising=False)
    for key, value in (env or {}).items():
        monkeypatch.setenv(key, value)
    capsys.readouterr()
    code = main(["serve", *args, "--port", "0"])
    return code, capsys.readouterr().err


def _serve(*args: str, env: dict[str, str] | None = None, timeout_s: float = 120) -> subprocess.CompletedProcess:
    """Run `pointact serve ...` in a subprocess to completion (a server that starts instead is killed:
    the test fails)."""
    full_env = {k: v for k, v in os.environ.items() if k != "POINTACT_API_KEY"} | (env or {})
    try:
        return subprocess.run(
            python_module_argv("pointact.cli.main", "serve", *args, "--port", "0"),
            capture_output=True, text=True, timeout=timeout_s, cwd=REPO_ROOT, env=full_env,
        )
    except subprocess.TimeoutExpired as err:
        pytest.fail(f"`pointact serve {' '.join(args)}` did not exit (it is serving?): {err.stderr!r}")


@pytest.mark.parametrize(
    ("args", "env", "source"),
    [(("--api-key", ""), None, "--api-key"), ((), {"POINTACT_API_KEY": ""}, "POINTACT_API_KEY"),
     (("--api-key", "   "), None, "--api-key")],
    ids=["empty-flag", "empty-variable", "blank-flag"],
)
def test_empty_api_key_is_refused_not_authentication_off(checkpoint, args, env, source):
    result = _serve(str(checkpoint), *args, env=env, timeout_s=60)  # the real process: exit code 2
    assert result.returncode == 2, result.stderr
    assert f"pointact serve: {source} is empty" in result.stderr and "Traceback" not in result.stderr


def test_short_api_key_and_negative_idle_timeout_are_usage_errors(checkpoint, capsys, monkeypatch):
    code, err = _serve_in_process(capsys, monkeypatch, str(checkpoint), "--api-key", "abc")
    assert code == 2 and "at least 8 characters" in err, err
    code, err = _serve_in_process(capsys, monkeypatch, str(checkpoint), "--idle-timeout", "-1")
    assert code == 2 and "--idle-timeout must be >= 0" in err, err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--threads", "0"), "--threads must be >= 1"),
        (("--threads", "-2"), "--threads must be >= 1"),
        (("--vlm-reuse-s", "-1"), "--vlm-reuse-s must be >= 0 seconds"),
        (("--vlm-reuse-s", "nan"), "--vlm-reuse-s must be a finite number"),
        (("--max-frame-mb", "0"), "--max-frame-mb must be > 0 MiB"),
        (("--max-frame-mb", "inf"), "--max-frame-mb must be a finite number"),
        (("--idle-timeout", "nan"), "--idle-timeout must be a finite number"),
        (("--max-connections", "0"), "max_connections must be an int >= 1"),
    ],
    ids=["threads-0", "threads-negative", "vlm-reuse-negative", "vlm-reuse-nan", "max-frame-0", "max-frame-inf",
         "idle-nan", "max-connections-0"],
)
def test_invalid_option_values_exit_2_with_one_line(tmp_path, capsys, monkeypatch, args, message):
    # options are checked before the checkpoint loads: with none there, a value let through exits 1
    # (cannot serve) instead of serving from inside the test
    code, err = _serve_in_process(capsys, monkeypatch, str(tmp_path / "no-checkpoint"), *args)
    assert code == 2, err
    assert err.strip().splitlines() == [err.strip()] and err.startswith(f"pointact serve: {message}"), err


def test_threads_0_through_the_real_process():
    result = _serve("no-such-checkpoint", "--threads", "0", timeout_s=60)  # options are checked first
    assert result.returncode == 2 and "pointact serve: --threads must be >= 1" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize(("choice", "host", "expected"), [
    ("auto", "127.0.0.1", True), ("auto", "::1", True), ("auto", "0.0.0.0", False),
    ("on", "0.0.0.0", True), ("off", "127.0.0.1", False),
])
def test_tracebacks_option(choice, host, expected):
    from pointact.cli.serve import send_tracebacks

    assert send_tracebacks(choice, host) is expected


def _broken_copy(checkpoint, tmp_path, name: str, damage) -> os.PathLike:
    import shutil

    broken = tmp_path / f"broken-{name}"
    shutil.copytree(checkpoint, broken)
    damage(broken / name)
    return broken


def _truncate(path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize(
    ("name", "damage", "message"),
    [
        ("model.safetensors", _truncate, "cannot be read (SafetensorError"),
        ("config.json", lambda p: p.write_text('{"policy_type": "pointact", '), "cannot be read (JSONDecodeError"),
        ("config.json", lambda p: p.write_text(json.dumps({"policy_type": "pointact", "chunk_size": "x"})), "does not describe a valid policy"),
        ("processor.json", lambda p: p.write_text("{not json"), "is not a valid processor description"),
        ("processor.json", lambda p: p.unlink(), "is missing, so the observation chain"),
    ],
    ids=["truncated-weights", "truncated-config", "invalid-config", "bad-processor", "no-processor"],
)
def test_broken_checkpoint_exits_1_with_one_line_naming_the_file(
    checkpoint, tmp_path, capsys, monkeypatch, name, damage, message
):
    broken = _broken_copy(checkpoint, tmp_path, name, damage)
    if name == "model.safetensors":  # one case through the real process and its exit status
        result = _serve(str(broken))
        code, err = result.returncode, result.stderr
    else:
        code, err = _serve_in_process(capsys, monkeypatch, str(broken))
    assert code == 1, err
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("pointact serve: cannot serve") and str(broken / name) in last and message in last, last


def test_load_policy_names_the_broken_file(checkpoint, tmp_path):
    from pointact.policy import load_policy

    broken = _broken_copy(checkpoint, tmp_path, "model.safetensors", _truncate)
    with pytest.raises(ValueError, match=r"model\.safetensors cannot be read .*truncated or corrupt"):
        load_policy(broken)
    bad_json = _broken_copy(checkpoint, tmp_path, "config.json", lambda p: p.write_text("[1, 2"))
    with pytest.raises(ValueError, match=r"config\.json cannot be read \(JSONDecodeError"):
        load_policy(bad_json)


def test_serve_flags_reach_the_server_idle_timeout_and_pixel_limit(checkpoint):
    argv = python_module_argv("pointact.cli.main", "serve", str(checkpoint), "--port", "0", "--threads", "1",
                              "--idle-timeout", "2", "--max-pixels", "2000")
    with ServerProcess(argv, ready_timeout_s=120, cwd=REPO_ROOT) as srv:
        obs = make_observation(np.random.default_rng(0), cameras=CAMERAS, state_dim=S)  # 2 x 32 x 40 pixels
        with websockets.sync.client.connect(f"ws://127.0.0.1:{srv.port}", proxy=None) as ws:
            unpackb(ws.recv(timeout=10))
            ws.send(packb(obs))
            answer = ws.recv(timeout=60)
        assert isinstance(answer, str) and "at most 2000 pixels" in answer and "--max-pixels" in answer, answer
        with websockets.sync.client.connect(f"ws://127.0.0.1:{srv.port}", proxy=None) as ws:
            unpackb(ws.recv(timeout=10))
            start = time.monotonic()
            with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
                ws.recv(timeout=30)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1001
        assert 1.5 < time.monotonic() - start < 25
        assert srv.alive(), srv.log()
