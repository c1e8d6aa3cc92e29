"""Shared test configuration: CPU, few threads, deterministic, offline."""

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = Path(os.environ.get("POINTACT_SHARED_DIR", REPO_ROOT.parent / "shared"))
FIXTURES_DIR = SHARED_DIR / "fixtures"
TESTS_DIR = Path(__file__).resolve().parent
#: rooms whose tests run with one torch thread (see ``_one_torch_thread``).
ONE_THREAD_ROOMS = frozenset({"policy", "ptv3", "vlm"})


@pytest.fixture(autouse=True)
def _seed_everything():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread(request):
    """One torch thread for the modules of ``ONE_THREAD_ROOMS``, restored after each module.

    Their tiny models are latency-bound: on a shared, oversubscribed 2-core machine OpenMP
    barriers make two threads far slower than one (small PTv3 ops ~50x, the tiny VLM ~20x), and
    the results do not depend on the thread count. Module scope (autouse fixtures run first
    within a scope), so module-scoped fixtures that build models run single-threaded too.
    """
    rel = Path(request.path).resolve().relative_to(TESTS_DIR)
    if rel.parts[0] not in ONE_THREAD_ROOMS:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return FIXTURES_DIR
