"""Cached side virtual environments holding the other side's released packages (LeRobot, openpi).

Their pins cannot live beside ours (openpi-client wants ``numpy < 2``; LeRobot wants a torch and a
torchvision that do not install next to our CPU torch), so each lives in its own venv in the
repository root (gitignored), built on first use and reused while its stamp (python version + the
exact install steps) matches. A test skips only when PyPI cannot be reached.

- ``.venv-openpi``: ``openpi-client`` + ``openpi-server`` (PyPI), ``numpy < 2``; no torch, no pointact.
- ``.venv-lerobot``: ``lerobot==0.4.4`` (its code unmodified; installed ``--no-deps`` since it caps torch
  below the CPU torch 2.13.0 this project runs on), the dependencies its dataset, robot and camera
  code import, pinned to LeRobot's own ranges, and torch 2.13.0 pinned by a constraint (never
  resolved). PyPI's torchvision does not import beside that torch, so the two torchvision entry
  points LeRobot's dataset code calls are stood in by ``tests/lerobot_standin/torchvision`` (put on
  ``PYTHONPATH`` by :func:`run_in_side_env`): ``transforms.ToTensor`` and ``io.VideoReader`` with
  ``set_video_backend("pyav")``, a PyAV frame reader; ``transforms.functional`` exists for
  ``lerobot.robots``' import of it, with no functions. Everything above it (``LeRobotDataset``, its
  metadata, parquet / ``datasets`` loading, timestamp queries and tolerance checks,
  ``decode_video_frames_torchvision``; ``LeRobotDataset.create / add_frame / save_episode / finalize``
  and LeRobot's own video encoder; ``SOFollower`` and its config) is LeRobot's code.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT, TESTS_DIR

STANDIN_DIR = TESTS_DIR / "lerobot_standin"


@dataclass(frozen=True)
class SideEnv:
    """A venv ``REPO_ROOT / name`` made by the pip installs ``steps`` (each a pip argument list), in order."""

    name: str
    steps: tuple[tuple[str, ...], ...]
    probe_url: str

    @property
    def path(self) -> Path:
        return REPO_ROOT / self.name

    @property
    def python(self) -> Path:
        return self.path / "bin" / "python"


#: openpi-client 0.1.2 imports typing-extensions without declaring it.
OPENPI_ENV = SideEnv(".venv-openpi", (
    ("openpi-client==0.1.2", "openpi-server==0.1.0", "numpy<2", "typing-extensions"),
), "https://pypi.org/simple/openpi-server/")

#: torch==2.13.0 in every step's constraints (``-c``): pip takes the CPU wheel on disk and never resolves another.
_TORCH_PIN = "torch==2.13.0"
LEROBOT_ENV = SideEnv(".venv-lerobot", (
    (_TORCH_PIN, "numpy>=2"),
    ("--no-deps", "lerobot==0.4.4"),
    # what lerobot.datasets, lerobot.robots.so_follower and lerobot.cameras import, in LeRobot 0.4.4's ranges
    ("datasets>=4.0.0,<5.0.0", "huggingface-hub>=0.34.2,<0.36.0", "av>=15.0.0,<16.0.0", "jsonlines>=4.0.0,<5.0.0",
     "packaging>=24.2,<26.0", "draccus==0.10.0", "pyserial>=3.5,<4.0", "deepdiff>=7.0.1,<9.0.0",
     "termcolor>=2.4.0,<4.0.0", "accelerate>=1.10.0,<2.0.0", "einops>=0.8.0,<0.9.0",
     "opencv-python-headless>=4.9.0,<4.13.0", "imageio>=2.34.0,<3.0.0", "pandas", "pyarrow", "pillow",
     # LeRobot's "feetech" extra: the SDK its FeetechMotorsBus (the SO follower's motor bus) is built on
     "feetech-servo-sdk>=1.0.0,<2.0.0",
     # what the bridge example needs of pointact-client (its source is put on PYTHONPATH)
     "msgpack", "websockets"),
    # LeRobot's "intelrealsense" extra: the RealSense SDK, whose software device makes real frames
    ("pyrealsense2>=2.55.1.6486,<2.57.0",),
), "https://pypi.org/simple/lerobot/")


def _pypi_unreachable(url: str) -> str | None:
    """None if PyPI answers, else why not."""
    try:
        with urllib.request.urlopen(url, timeout=15):
            return None
    except (urllib.error.URLError, OSError) as exc:
        return str(exc)


def side_python(env: SideEnv) -> Path:
    """The python of ``env``, built (once, then cached) when missing or stale.

    A venv whose stamp holds the first steps of ``env.steps`` gets only the steps after them; any other
    difference (python version, a changed step) rebuilds it."""
    stamp_path = env.path / "pointact-stamp.json"
    want = [list(s) for s in env.steps]
    stamp = {"python": list(sys.version_info[:2]), "steps": want}
    try:
        have = json.loads(stamp_path.read_text()) if env.python.exists() else None
    except (OSError, ValueError):
        have = None
    if have == stamp:
        return env.python
    done = 0
    if have is not None and have.get("python") == stamp["python"] and have.get("steps") == want[: len(have["steps"])]:
        done = len(have["steps"])
    else:
        shutil.rmtree(env.path, ignore_errors=True)
        subprocess.run([sys.executable, "-m", "venv", str(env.path)], check=True, capture_output=True, timeout=300)
    start = time.perf_counter()
    constraints = env.path / "constraints.txt"
    constraints.write_text(_TORCH_PIN + "\n")
    for step in env.steps[done:]:
        pip = subprocess.run([str(env.python), "-m", "pip", "install", "--disable-pip-version-check", "-q",
                              "-c", str(constraints), *step], capture_output=True, text=True, timeout=1500)
        if pip.returncode != 0:
            shutil.rmtree(env.path, ignore_errors=True)
            why = _pypi_unreachable(env.probe_url)
            if why is not None:
                pytest.skip(f"PyPI is unreachable ({why}): cannot build {env.name}")
            pytest.fail(f"pip could not install {step} into {env.path}:\n{pip.stdout[-2000:]}\n{pip.stderr[-2000:]}")
    stamp_path.write_text(json.dumps(stamp))
    sys.stderr.write(f"built {env.name} ({len(env.steps) - done} pip steps) in {time.perf_counter() - start:.0f} s\n")
    return env.python


def run_in_side_env(env: SideEnv, script: Path, *args: str, timeout: float = 300, cwd: Path | None = None,
                    extra_path: tuple[Path, ...] = ()) -> subprocess.CompletedProcess:
    """Run ``script args`` with the side env's python; fails the test with its output when it fails.

    The LeRobot env gets the torchvision stand-in on ``PYTHONPATH`` (nothing of pointact's ``src``)."""
    python = side_python(env)
    path = [*(str(p) for p in extra_path), *([str(STANDIN_DIR)] if env is LEROBOT_ENV else [])]
    run_env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    run_env.update(PYTHONPATH=os.pathsep.join(path), HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    if cwd is not None:  # LeRobot's and datasets' caches inside the test's folder
        run_env["HF_HOME"] = str(cwd / ".hf-home")
    proc = subprocess.run([str(python), str(script), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd or REPO_ROOT, env=run_env)
    if proc.returncode != 0:
        pytest.fail(f"{script.name} failed in {env.name} (rc {proc.returncode}):\n{proc.stdout[-3000:]}\n"
                    f"{proc.stderr[-4000:]}")
    return proc
