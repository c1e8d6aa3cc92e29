"""The trainer's malloc policy: buffers freed by a step are reused, not page-faulted in again.

Each case runs in a fresh interpreter: ``mallopt`` settings are process-wide and permanent.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc malloc settings"
)

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository

# Rounds of a step-like pattern: a dozen ~8 MB tensors alive together, then all freed. Prints
# keep_freed_memory()'s answer and the minor page faults of ten rounds after a first one.
_PROBE = """
import resource, sys, torch
from pointact.train.malloc import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else None

def step_like():
    buffers = [torch.ones(2_000_000 + 1000 * i) for i in range(12)]
    del buffers

step_like()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    step_like()
print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _clean_env() -> dict[str, str]:
    """This environment without glibc's malloc variables, the opt-out and torch's huge-page switch."""
    drop = ("POINTACT_MALLOC", "THP_MEM_ALLOC_ENABLE")
    return {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k not in drop}


def _thp_always() -> bool:
    try:
        return "[always]" in open("/sys/kernel/mm/transparent_hugepage/enabled").read()
    except OSError:
        return False


def _probe(mode: str, **env: str) -> tuple[str, int]:
    clean = _clean_env()
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], env={**clean, **env}, capture_output=True,
                         text=True, check=True, timeout=120).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(_thp_always(), reason="transparent huge pages 'always': fresh 8 MB buffers fault in a few huge pages")
def test_freed_buffers_are_reused_without_page_faults() -> None:
    _, faults_default = _probe("default")
    applied, faults_kept = _probe("keep")
    assert applied == "True"
    # measured: ~47,000 faults with glibc's defaults (the heap top is trimmed and refaulted every round), ~10,000 kept
    assert faults_kept * 2 < faults_default, (faults_kept, faults_default)


@pytest.mark.skipif(_thp_always(), reason="transparent huge pages 'always': fresh 8 MB buffers fault in a few huge pages")
def test_opt_out_and_the_users_own_glibc_settings_win() -> None:
    applied, faults_opt_out = _probe("keep", POINTACT_MALLOC="default")
    assert applied == "False"
    applied, _ = _probe("keep", MALLOC_TRIM_THRESHOLD_="1048576")
    assert applied == "False"
    _, faults_kept = _probe("keep")
    # glibc's defaults: faults like without the call (47,000-162,000 measured in different runs), not the
    # ~10,000 of the settings applied; against the applied case, not the noisy defaults' count
    assert faults_opt_out > 2 * faults_kept, (faults_opt_out, faults_kept)


def test_trainer_applies_it(tmp_path) -> None:
    script = f"""
import torch
from pointact.train import malloc
from pointact.train.trainer import Trainer
from tests.train._tiny import TinyDataset, TinyPolicy, tiny_collate, tiny_train_config
cfg = tiny_train_config({str(tmp_path)!r}, steps=1)
assert not malloc._applied
Trainer(cfg, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(), collate_fn=tiny_collate, progress=False)
print(malloc._applied)
"""
    out = subprocess.run([sys.executable, "-c", script], env=_clean_env(), cwd=_ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-1] == "True"


# ---------------------------------------------------------------- mimalloc, preloaded by the command
def _mimalloc() -> str | None:
    from pointact.train.malloc import mimalloc_library

    return mimalloc_library()


needs_mimalloc = pytest.mark.skipif(_mimalloc() is None, reason="cmeel-mimalloc (the train extra) not installed")


def _command_env(**env: str) -> dict[str, str]:
    """A clean environment (no malloc setting, no allocator preloaded, no relaunch mark) plus ``env``."""
    from pointact.train.malloc import allocator_env

    clean = allocator_env("default", _clean_env())
    del clean["POINTACT_MALLOC"]
    return {**clean, **env}


def _pointact(*args: str, **env: str) -> subprocess.CompletedProcess:
    """``python -m pointact.cli.main ARGS`` (how `make demo` runs the command), from the repository root."""
    return subprocess.run([sys.executable, "-m", "pointact.cli.main", *args], env=_command_env(**env), cwd=_ROOT,
                          capture_output=True, text=True, timeout=300)


@needs_mimalloc
def test_the_command_relaunches_itself_under_mimalloc() -> None:
    out = _pointact("-v", "train", "--list")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "malloc: mimalloc (preloaded)" in out.stderr
    assert "metaworld_demo" in out.stdout  # the relaunched process ran the command with its arguments
    assert _pointact("no-such-command").returncode == 2  # argparse's exit status comes through the exec


@needs_mimalloc
def test_relaunch_opt_outs() -> None:
    from pointact.train.malloc import RELAUNCHED_ENV

    assert "malloc: glibc" in _pointact("-v", "train", "--list", POINTACT_MALLOC="glibc").stderr
    # a process marked as relaunched never execs again (no loop when the preload did not take)
    assert "malloc: glibc" in _pointact("-v", "train", "--list", **{RELAUNCHED_ENV: "1"}).stderr
    # an allocator the user preloads is kept (here mimalloc itself, without the relaunch's mark)
    out = _pointact("-v", "train", "--list", LD_PRELOAD=_mimalloc())
    assert "malloc: mimalloc (preloaded)" in out.stderr
    bad = _pointact("train", "--list", POINTACT_MALLOC="jemalloc")
    assert bad.returncode != 0 and "use mimalloc (the default), glibc or default" in bad.stderr


_STEPS = """
import hashlib, torch
from pointact.policy import PointACTConfig, make_policy
from pointact.train.malloc import keep_freed_memory, preloaded_allocator
from tests.policy._synth import TOKEN_DIM, make_batch
kept = keep_freed_memory()
torch.manual_seed(0)
torch.set_num_threads(1)
policy = make_policy(PointACTConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM, state_dim=3, action_dim=2))
opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
for seed in range(3):
    loss, _ = policy(make_batch([60, 23, 150], seed=seed, chunk=policy.config.chunk_size))
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
print(preloaded_allocator(), kept, hashlib.sha1(b"".join(p.detach().numpy().tobytes() for p in policy.parameters())).hexdigest())
"""


@needs_mimalloc
def test_training_steps_are_bitwise_the_same_under_mimalloc() -> None:
    """The allocator changes addresses only: three AdamW steps of a tiny PointACT give equal bits."""
    results = {}
    from pointact.train.malloc import allocator_env

    for name in ("glibc", "mimalloc"):
        out = subprocess.run([sys.executable, "-c", _STEPS], env=allocator_env(name, _clean_env()), cwd=_ROOT,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        results[name] = out.stdout.split()
    assert results["glibc"][:2] == ["None", "True"]  # glibc serves it: the trainer's mallopt settings apply
    assert results["mimalloc"][:2] == ["mimalloc", "False"]  # mimalloc serves it: glibc's settings do not
    assert results["glibc"][2] == results["mimalloc"][2]
