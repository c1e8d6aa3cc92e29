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


#: the packages of docs/extending.md that act as a user's own (``toy_policy``, ``toy_reach``)
EXAMPLES = REPO_ROOT / "examples"


def cli_env(plugins: str | None = None) -> dict[str, str]:
    """The test environment for a ``pointact`` subprocess: absolute PYTHONPATH (it may run elsewhere) with
    ``examples/`` on it, one thread, and ``POINTACT_PLUGINS=plugins`` (unset for ``None``)."""
    paths = [*os.environ.get("PYTHONPATH", "").split(os.pathsep), str(EXAMPLES)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(os.path.abspath(p) for p in paths if p),
           "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    env.pop("POINTACT_PLUGINS", None)
    if plugins is not None:
        env["POINTACT_PLUGINS"] = plugins
    return env


def cli_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "pointact.cli.main", *map(str, args)]


def run_cli(*args: str, timeout: float = 300, cwd: Path = REPO_ROOT, plugins: str | None = None
            ) -> subprocess.CompletedProcess:
    """``python -m pointact.cli.main ARGS``: the real entry point; stdout and stderr captured as text."""
    return subprocess.run(cli_argv(*args), capture_output=True, text=True, timeout=timeout, env=cli_env(plugins),
                          cwd=cwd)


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


@pytest.fixture
def toy_policy_imported():
    """``toy_policy`` imported in this process, and unregistered afterwards (the registries are process-wide)."""
    from pointact.policy.config import POLICY_CONFIGS
    from pointact.policy.factory import POLICY_CLASSES
    from pointact.train.experiments import EXPERIMENTS

    sys.path.insert(0, str(EXAMPLES))
    try:
        import toy_policy

        yield toy_policy
    finally:
        sys.path.remove(str(EXAMPLES))
        POLICY_CONFIGS.unregister("toy_mlp")
        POLICY_CLASSES.unregister("toy_mlp")
        EXPERIMENTS.unregister("toy_mlp_metaworld")
        EXPERIMENTS.unregister("toy_mlp_reach")
        for name in [m for m in sys.modules if m == "toy_policy" or m.startswith("toy_policy.")]:
            del sys.modules[name]
