"""Fixtures of the CLI tests: ``pointact`` run as a real subprocess, and one tiny ``pointact demo`` run
(collect -> train with the VLM feature cache -> eval on Meta-World) whose outputs the other commands use."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT

#: ``pointact demo`` at toy size: 1 task, 1 expert episode, 2 training steps of batch 4, 1 evaluation episode.
TINY_DEMO = [
    "demo", "--tasks", "reach", "--episodes", "1", "--eval-episodes", "1", "--steps", "2", "--workers", "1",
    "--eval-max-steps", "4", "--videos", "0", "--no-progress",
    "--set", "global_batch_size=4", "--set", "num_workers=0", "--set", "schedule.warmup_steps=1", "--set", "log_every=1",
]  # fmt: skip


def cli_env() -> dict[str, str]:
    """The test environment for a ``pointact`` subprocess: absolute PYTHONPATH (it may run elsewhere), one thread."""
    path = os.pathsep.join(os.path.abspath(p) for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p)
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}


def cli_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "pointact.cli.main", *map(str, args)]


def run_cli(*args: str, timeout: float = 300, cwd: Path = REPO_ROOT) -> subprocess.CompletedProcess:
    """``python -m pointact.cli.main ARGS``: the real entry point; stdout and stderr captured as text."""
    return subprocess.run(cli_argv(*args), capture_output=True, text=True, timeout=timeout, env=cli_env(), cwd=cwd)


def explain(proc: subprocess.CompletedProcess) -> str:
    return f"exit {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}"


@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory) -> Path:
    """A finished tiny ``pointact demo`` run (``episodes/``, ``vlm_cache/``, ``train/``, ``eval/``)."""
    pytest.importorskip("metaworld", reason="needs the sim extra: pip install 'pointact[sim]'")
    out = tmp_path_factory.mktemp("demo")
    proc = run_cli(*TINY_DEMO, "--out", out, timeout=600)
    assert proc.returncode == 0, explain(proc)
    return out
