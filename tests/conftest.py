"""Shared test configuration: CPU, few threads, deterministic, offline; the fixtures, all in the repository."""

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
TESTS_DIR = Path(__file__).resolve().parent
#: the fixtures the suite needs, all inside the repository (nothing beside it is read).
FIXTURES_DIR = TESTS_DIR / "fixtures"
#: optional: a folder of further ``ptv3_reference*`` sets to check as well (never required).
EXTRA_FIXTURES_ENV = "POINTACT_EXTRA_FIXTURES_DIR"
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
def fixtures_dir(tmp_path_factory) -> Path:
    """The repository's fixtures, complete: ``ptv3_reference/`` with its weights rebuilt from their
    seed (``make_weights.py``; the repository keeps the recipe, not 16.8 MB of random draws), plus
    the ``ptv3_reference*`` sets of ``$POINTACT_EXTRA_FIXTURES_DIR`` where that is set."""
    import importlib.util

    root = tmp_path_factory.mktemp("fixtures")
    source = FIXTURES_DIR / "ptv3_reference"
    target = root / "ptv3_reference"
    target.mkdir()
    for name in ("config.json", "reference.json", "input.npz", "expected.npz"):
        (target / name).symlink_to(source / name)
    spec = importlib.util.spec_from_file_location("ptv3_reference_weights", source / "make_weights.py")
    make_weights = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_weights)
    make_weights.write(target)
    extra = os.environ.get(EXTRA_FIXTURES_ENV)
    for i, path in enumerate(sorted(Path(extra).glob("ptv3_reference*")) if extra else []):
        (root / f"ptv3_reference_extra{i}_{path.name}").symlink_to(path.resolve())
    return root
