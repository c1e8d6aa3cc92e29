"""Atomic training checkpoints with exact resume.

Layout of ``<run_dir>/checkpoints``::

    step_00001000/                 # also a from_pretrained directory
        config.json, model.safetensors, ...   (policy.save_pretrained)
        train_config.json          # the full TrainConfig of the run
        training_state/
            state.json             # step, data position, lr schedule, best metric, world size
            optimizer.pt           # optimiser state_dict
            rng.pt                 # python / numpy / torch (/ cuda) RNG states of every process
        manifest.json              # size + sha256 of every file above (written last)
    last -> step_00001000          # symlinks, switched atomically
    best -> step_00000500

A checkpoint is written into ``.tmp-step_XXXXXXXX``, every file fsync'ed, then renamed into
place (an atomic directory rename on POSIX), and only then do ``last``/``best`` move and old
checkpoints get pruned. An interrupted write leaves at most a ``.tmp-*`` directory, which is
never read and is removed at the next start.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
STATE_DIR = "training_state"
MANIFEST = "manifest.json"
TMP_PREFIX = ".tmp-"


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt or belongs to another configuration."""


def step_dir_name(step: int) -> str:
    return f"step_{step:08d}"


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True))


def capture_rng_state() -> dict[str, Any]:
    """RNG states of this process, as tensors / plain types (loadable with ``weights_only=True``)."""
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "python": [list(random.getstate()[1]), random.getstate()[0], random.getstate()[2]],
        "numpy": {
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    internal, version, gauss = state["python"]
    random.setstate((version, tuple(int(x) for x in internal), gauss))
    n = state["numpy"]
    np.random.set_state(
        ("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


@dataclass
class LoadedCheckpoint:
    """What :func:`load_training_state` reads back; the policy loads its own weights from ``path``
    (``load_checkpoint_weights``, the one reader of ``model.safetensors``)."""

    path: Path
    state: dict[str, Any]
    optimizer: dict[str, Any]
    rng: list[dict[str, Any]]
    train_config: dict[str, Any]


def write_checkpoint(
    ckpt_root: Path,
    step: int,
    *,
    policy: torch.nn.Module,
    optimizer_state: dict[str, Any],
    rng_states: list[dict[str, Any]],
    state: dict[str, Any],
    train_config: dict[str, Any],
) -> Path:
    """Write checkpoint ``step`` atomically under ``ckpt_root``; returns its final directory.

    Called on the main process only. ``policy`` must provide ``save_pretrained(dir)``.
    """
    ckpt_root.mkdir(parents=True, exist_ok=True)
    final = ckpt_root / step_dir_name(step)
    tmp = ckpt_root / f"{TMP_PREFIX}{final.name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        policy.save_pretrained(tmp)
        _write_json(tmp / "train_config.json", train_config)
        (tmp / STATE_DIR).mkdir()
        _write_json(tmp / STATE_DIR / "state.json", {"format_version": FORMAT_VERSION, **state})
        torch.save(optimizer_state, tmp / STATE_DIR / "optimizer.pt")
        torch.save(rng_states, tmp / STATE_DIR / "rng.pt")
        files = sorted(p for p in tmp.rglob("*") if p.is_file())
        manifest = {
            str(p.relative_to(tmp)): {"size": p.stat().st_size, "sha256": _sha256(p)} for p in files
        }
        _write_json(tmp / MANIFEST, {"format_version": FORMAT_VERSION, "step": step, "files": manifest})
        for p in [*files, tmp / MANIFEST]:
            _fsync_file(p)
        for d in {p.parent for p in files} | {tmp}:
            _fsync_dir(d)
        if final.exists():  # re-training over an older branch of the run: swap, never mix files
            old = ckpt_root / f"{TMP_PREFIX}old-{final.name}"
            if old.exists():
                shutil.rmtree(old)
            final.rename(old)
            tmp.rename(final)
            shutil.rmtree(old)
        else:
            tmp.rename(final)
        _fsync_dir(ckpt_root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def point_link(ckpt_root: Path, link_name: str, target: Path) -> None:
    """Atomically make ``ckpt_root/link_name`` a relative symlink to ``target``."""
    link = ckpt_root / link_name
    tmp = ckpt_root / f"{TMP_PREFIX}{link_name}"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(target.name, tmp)
    os.replace(tmp, link)
    _fsync_dir(ckpt_root)


def list_checkpoints(ckpt_root: Path) -> list[Path]:
    """Complete checkpoint directories, oldest first."""
    if not ckpt_root.is_dir():
        return []
    dirs = [p for p in ckpt_root.iterdir() if p.name.startswith("step_") and p.is_dir() and not p.is_symlink()]
    return sorted(dirs, key=lambda p: p.name)


def prune_checkpoints(ckpt_root: Path, keep_last_n: int) -> None:
    """Delete all but the newest ``keep_last_n`` checkpoints, never the ones ``last``/``best`` point to."""
    protected = {(ckpt_root / name).resolve() for name in ("last", "best") if (ckpt_root / name).is_symlink()}
    ckpts = list_checkpoints(ckpt_root)
    for path in ckpts[: max(len(ckpts) - keep_last_n, 0)]:
        if path.resolve() not in protected:
            shutil.rmtree(path)


def remove_stale_tmp(ckpt_root: Path) -> None:
    """Remove the leftovers of interrupted writes (``.tmp-*``); complete checkpoints are untouched."""
    if not ckpt_root.is_dir():
        return
    for p in ckpt_root.iterdir():
        if p.name.startswith(TMP_PREFIX):
            log.warning("removing %s, left over by an interrupted checkpoint write", p)
            if p.is_symlink() or p.is_file():
                p.unlink()
            else:
                shutil.rmtree(p, ignore_errors=True)


def verify_checkpoint(path: Path) -> dict[str, Any]:
    """Check the manifest (every file present, same size and sha256); returns the manifest."""
    path = Path(path).resolve()
    if not path.exists():
        raise CheckpointError(
            f"checkpoint {path} does not exist; train without --resume to start a new run, or point to an "
            "existing checkpoint directory"
        )
    manifest_path = path / MANIFEST
    try:
        manifest = json.loads(manifest_path.read_text())
        files = manifest["files"]
        if not isinstance(files, dict) or not all(
            isinstance(m, dict) and isinstance(m.get("size"), int) and isinstance(m.get("sha256"), str)
            for m in files.values()
        ):
            raise ValueError("'files' must map each path to its size and sha256")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(
            f"checkpoint {path} is incomplete or corrupt: cannot read {MANIFEST} ({exc}); resume from an older "
            f"checkpoint (pass its directory) or delete {path}"
        ) from exc
    for rel, meta in files.items():
        f = path / rel
        if not f.is_file():
            raise CheckpointError(f"checkpoint {path} is corrupt: {rel} is missing; resume from an older checkpoint")
        if f.stat().st_size != meta["size"] or _sha256(f) != meta["sha256"]:
            raise CheckpointError(
                f"checkpoint {path} is corrupt: {rel} does not match its recorded size/sha256 (truncated or "
                "modified); resume from an older checkpoint"
            )
    return manifest


def load_training_state(path: Path) -> LoadedCheckpoint:
    """Verify and read the training state of checkpoint ``path`` (a step dir or the ``last`` link)."""
    path = Path(path)
    verify_checkpoint(path)
    try:
        state = json.loads((path / STATE_DIR / "state.json").read_text())
        train_config = json.loads((path / "train_config.json").read_text())
        optimizer = torch.load(path / STATE_DIR / "optimizer.pt", map_location="cpu", weights_only=True)
        rng = torch.load(path / STATE_DIR / "rng.pt", map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(
            f"checkpoint {path} cannot be read ({type(exc).__name__}: {exc}); resume from an older checkpoint "
            "(pass its directory)"
        ) from exc
    if not isinstance(state, dict) or state.get("format_version") != FORMAT_VERSION:
        version = state.get("format_version") if isinstance(state, dict) else None
        raise CheckpointError(
            f"checkpoint {path} has format version {version}, this pointact writes "
            f"{FORMAT_VERSION}; resume it with the pointact version that wrote it"
        )
    return LoadedCheckpoint(path=path.resolve(), state=state, optimizer=optimizer, rng=rng, train_config=train_config)
