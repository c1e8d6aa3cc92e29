"""The training loop.

One explicit loop, in the spirit of nanoGPT's ``train.py``:

    for step in range(start, steps):
        set lr(step)                                  # warm-up + cosine
        for micro in range(grad_accum_steps):         # DDP syncs gradients on the last one
            loss, metrics = policy(batch)             # bf16 autocast
            backward(loss * weight[micro])            # valid steps of this micro-batch / global
        clip grad norm; optimizer.step()
        log every log_every, evaluate every eval_every (no grad), checkpoint every ckpt_every

Distribution goes through ``accelerate``: one process per GPU (``accelerate launch`` /
``torchrun``), DDP over NCCL, or over gloo for several CPU processes. The data order is a
function of (seed, step) only (see :mod:`pointact.train.sampler`), so a run resumed from
``<run_dir>/checkpoints/last`` sees the same batches, RNG streams and optimiser state as an
uninterrupted one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import logging
import math
import random
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from pointact.train.checkpoint import (
    CheckpointError,
    capture_rng_state,
    list_checkpoints,
    load_model_weights,
    load_training_state,
    point_link,
    prune_checkpoints,
    remove_stale_tmp,
    restore_rng_state,
    write_checkpoint,
)
from pointact.train.config import TrainConfig, config_fingerprint, diff_dicts
from pointact.train.loggers import make_logger
from pointact.train.optim import build_optimizer, lr_at
from pointact.train.sampler import GlobalBatchSampler, PositionSeededDataset
from pointact.train.threads import apply_thread_policy

log = logging.getLogger(__name__)

EvalFn = Callable[[nn.Module, int], dict[str, float]]
"""Periodic evaluation hook: ``(policy, step) -> {"success_rate": 0.8, ...}``.

Runs on the main process, with the unwrapped policy in ``eval()`` mode under ``torch.no_grad()``;
its keys are logged with an ``eval/`` prefix. It never perturbs the training RNG streams.
"""


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    step: int  # optimiser steps completed
    run_dir: Path
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    stopped_early: bool = False  # a SIGTERM / SIGUSR1 ended the run (after writing a checkpoint)
    metrics: dict[str, float] = field(default_factory=dict)  # the last logged values
    policy: nn.Module | None = None  # the trained (unwrapped) policy


class _StopOnSignal:
    """SIGTERM / SIGUSR1 (cluster preemption, ``scancel``) -> finish the step, checkpoint, return.

    Handlers are installed only from the main thread and restored on exit.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGUSR1)

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True
        log.warning("received signal %d: stopping after the current step", signum)

    def __enter__(self) -> _StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    return batch  # lists of images / strings stay on the host


def build_training_data(cfg: TrainConfig) -> tuple[Any, Callable | None, dict[str, Any] | None]:
    """``(dataset, collate_fn, norm_stats)`` for ``cfg.data`` via :mod:`pointact.data`.

    An unseeded data config gets ``cfg.seed`` so augmentations are reproducible (exact resume).
    The dataset's ``processor`` (checked against the store's metadata) goes into every checkpoint.
    """
    from pointact import data as pdata

    if cfg.data is None:
        raise ValueError(
            f"experiment {cfg.name!r} has no data config; pick an experiment with data (pointact train --list) "
            "or pass a dataset to train()"
        )
    data_cfg = cfg.data
    if getattr(data_cfg, "seed", 0) is None:
        data_cfg = dataclasses.replace(data_cfg, seed=cfg.seed)
    dataset = pdata.make_dataset(data_cfg, train=True, policy_config=cfg.policy)
    # the statistics of what the policy predicts: a keyframe dataset's target column (e.g. the
    # stored keyframe poses), not necessarily the store's low-level actions
    target = getattr(dataset, "target", "action")
    stats = pdata.compute_dataset_stats(dataset.store, keys=("state", target),
                                        episodes=getattr(data_cfg, "episodes", None))
    stats["action"] = stats.pop(target)
    return dataset, pdata.collate_samples, stats


def _policy_config_for_training(cfg: TrainConfig) -> Any:
    """``cfg.policy`` with the training switches that live in the policy config (gradient checkpointing)."""
    policy_cfg = cfg.policy
    if cfg.init_from and getattr(policy_cfg, "pretrained_ptv3_path", None):  # the checkpoint's expert replaces it
        policy_cfg = dataclasses.replace(policy_cfg, pretrained_ptv3_path=None)
    if cfg.gradient_checkpointing:
        if not hasattr(policy_cfg, "gradient_checkpointing"):
            raise ValueError(
                f"{type(policy_cfg).__name__} has no gradient_checkpointing switch; set --gradient_checkpointing=false"
            )
        policy_cfg = dataclasses.replace(policy_cfg, gradient_checkpointing=True)
    return policy_cfg


def _enable_gradient_checkpointing(policy: nn.Module) -> None:
    """For a policy passed in as an instance: its ``gradient_checkpointing_enable()`` or config switch."""
    enable = getattr(policy, "gradient_checkpointing_enable", None)
    if enable is not None:
        enable()
    elif hasattr(policy, "grad_ckpt"):
        policy.grad_ckpt = True
    else:
        raise ValueError(
            f"{type(policy).__name__} has no gradient_checkpointing_enable(); set --gradient_checkpointing=false"
        )


def _make_vlm_cache(cfg: TrainConfig, policy: nn.Module) -> Any:
    """The frozen-VLM feature cache of ``cfg.vlm_cache_dir`` (``None`` when off)."""
    if not cfg.vlm_cache_dir:
        return None
    backbone = getattr(policy, "vlm_backbone", None)
    if backbone is None or not getattr(policy, "vlm_frozen", False):
        raise ValueError("vlm_cache_dir needs a policy with a frozen VLM backbone; unset --vlm_cache_dir")
    from pointact.vlm import VLMFeatureCache

    return VLMFeatureCache(cfg.vlm_cache_dir, backbone)


class _WithProcessor:
    """``save_pretrained`` of the policy plus the run's ``processor.json`` (its inference chain)."""

    def __init__(self, policy: nn.Module, processor: Any) -> None:
        self.policy, self.processor = policy, processor

    def save_pretrained(self, directory: str | Path) -> Path:
        out = self.policy.save_pretrained(directory)
        if self.processor is not None:
            self.processor.save(directory)
        return out


class _MetricWindow:
    """Accumulates detached per-step metrics between log steps (no host sync until ``mean``)."""

    def __init__(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.count = 0

    def add(self, metrics: dict[str, Any]) -> None:
        for key, value in metrics.items():
            t = value.detach().float() if isinstance(value, torch.Tensor) else torch.tensor(float(value))
            if t.numel() != 1:
                continue
            self.sums[key] = self.sums.get(key, 0.0) + t.reshape(())
        self.count += 1

    def means(self, device: torch.device) -> tuple[list[str], torch.Tensor]:
        keys = sorted(self.sums)
        return keys, torch.stack([self.sums[k].to(device) for k in keys]) / max(self.count, 1)

    def reset(self) -> None:
        self.sums, self.count = {}, 0


def train(
    cfg: TrainConfig,
    *,
    resume: bool = False,
    resume_from: str | Path | None = None,
    policy: nn.Module | None = None,
    dataset: Any = None,
    collate_fn: Callable | None = None,
    eval_fn: EvalFn | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train ``cfg``; returns when ``cfg.steps`` optimiser steps are done.

    Args:
        cfg: the run configuration.
        resume: continue from ``<run_dir>/checkpoints/last`` (or ``resume_from``).
        policy: a policy instance to train instead of ``make_policy(cfg.policy)``; it must honour
            the policy contract (``forward(batch) -> (loss, metrics)``, ``save_pretrained``).
        dataset / collate_fn: a map-style dataset of samples and its collate function, instead of
            the ones built from ``cfg.data``.
        eval_fn: periodic evaluation hook (see :data:`EvalFn`), every ``cfg.eval_every`` steps.
        progress: show the progress bar (main process only); without it, a log line every ``cfg.log_every`` steps.

    Without ``resume``, a run directory that already holds checkpoints is refused (nothing is
    overwritten); with it, a checkpoint of another configuration is refused.
    """
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs, InitProcessGroupKwargs, gather_object

    accelerator = Accelerator(
        cpu=cfg.cpu,
        mixed_precision="no",  # autocast is explicit below
        kwargs_handlers=[
            DistributedDataParallelKwargs(find_unused_parameters=cfg.find_unused_parameters),
            InitProcessGroupKwargs(timeout=datetime.timedelta(seconds=cfg.dist_timeout_s)),
        ],
    )
    rank, world = accelerator.process_index, accelerator.num_processes
    is_main = accelerator.is_main_process
    device = accelerator.device
    micro_bs = cfg.per_process_batch_size(world)
    apply_thread_policy(cfg.num_workers, cfg.num_threads)  # cores left after the data workers
    run_dir = cfg.run_dir
    ckpt_root = run_dir / "checkpoints"
    cfg_dict = cfg.to_dict()

    # ---- resume point (read-only: nothing on disk changes before this succeeds) ----
    loaded = None
    if resume or resume_from is not None:
        loaded = load_training_state(Path(resume_from) if resume_from is not None else _resume_path(ckpt_root))
        diffs = diff_dicts(config_fingerprint(loaded.train_config), config_fingerprint(cfg_dict))
        if diffs:
            raise CheckpointError(
                f"checkpoint {loaded.path} was written by another configuration:\n  "
                + "\n  ".join(diffs[:20])
                + "\nresume with the same experiment and overrides, or start a new run in another --output_dir"
            )
    elif list_checkpoints(ckpt_root):
        raise ValueError(
            f"{ckpt_root} already holds checkpoints; pass --resume to continue that run, or choose another "
            "--output_dir (nothing was overwritten)"
        )
    start_step = int(loaded.state["step"]) if loaded else 0
    if start_step > cfg.steps:
        raise ValueError(f"checkpoint is at step {start_step}, beyond steps={cfg.steps}; raise --steps to continue")
    accelerator.wait_for_everyone()
    if is_main:
        remove_stale_tmp(ckpt_root)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "train_config.json").write_text(cfg.to_json())

    # ---- data, policy, optimiser ----
    seed_everything(cfg.seed)  # identical initial weights on every process
    stats = None
    if dataset is None:
        dataset, built_collate, stats = build_training_data(cfg)
        collate_fn = collate_fn or built_collate
    processor = getattr(dataset, "processor", None)
    if processor is None and is_main:
        log.warning("the dataset has no processor: checkpoints get no processor.json, and evaluation / serving "
                    "will rebuild it from train_config.json; build the dataset with pointact.data.make_dataset")
    if policy is None:
        from pointact.policy import make_policy

        policy = make_policy(_policy_config_for_training(cfg))
    elif cfg.gradient_checkpointing:
        _enable_gradient_checkpointing(policy)
    if stats is not None and loaded is None and hasattr(policy, "set_norm_stats"):
        if getattr(policy, "uses_feat_stats", False):
            from pointact.data import compute_feature_stats

            stats = {**stats, "feat": compute_feature_stats(dataset)}
        policy.set_norm_stats(stats)
    if cfg.init_from and loaded is None:  # fine-tuning: after the new data's statistics are set
        from pointact.train.init_from import init_from_checkpoint

        report = init_from_checkpoint(policy, cfg.init_from, train_config=cfg_dict, reinit=cfg.init_reinit)
        if is_main:
            report.write(run_dir)
    vlm_cache = _make_vlm_cache(cfg, policy)
    if loaded is not None:
        load_model_weights(policy, loaded.path)
    policy.to(device)
    optimizer = build_optimizer(policy, cfg.optim)
    if loaded is not None:
        try:
            optimizer.load_state_dict(loaded.optimizer)
        except (ValueError, KeyError, RuntimeError) as exc:
            raise CheckpointError(f"optimizer state of {loaded.path} does not fit this policy: {exc}") from exc
    model, optimizer = accelerator.prepare(policy, optimizer)

    sampler = GlobalBatchSampler(
        len(dataset),
        cfg.global_batch_size,
        world_size=world,
        rank=rank,
        grad_accum_steps=cfg.grad_accum_steps,
        seed=cfg.seed,
        start_step=start_step,
    )
    loader = DataLoader(
        PositionSeededDataset(dataset, cfg.seed),
        batch_sampler=sampler,
        collate_fn=collate_fn,
        num_workers=cfg.num_workers,
        pin_memory=device.type == "cuda",
        persistent_workers=cfg.num_workers > 0,
    )
    batches: Iterator = iter(loader)

    # ---- RNG streams (model-side randomness: dropout, noise, shuffled orders) ----
    if loaded is not None and len(loaded.rng) == world:
        restore_rng_state(loaded.rng[rank])
    else:
        if loaded is not None:
            log.warning(
                "checkpoint was written by %d processes, resuming on %d: data order stays exact, RNG streams are "
                "re-seeded",
                len(loaded.rng),
                world,
            )
        seed_everything(cfg.seed * 1000 + rank + 7919 * start_step)

    best = dict(loaded.state.get("best", {})) if loaded else {}
    latest: dict[str, float] = {}
    logger = (
        make_logger(cfg.logger, run_dir, name=cfg.name, config=cfg_dict, project=cfg.wandb_project)
        if is_main
        else None
    )
    autocast = (
        torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        if cfg.mixed_precision == "bf16"
        else contextlib.nullcontext()
    )
    from tqdm.auto import tqdm

    bar = tqdm(total=cfg.steps, initial=start_step, disable=not (is_main and progress), dynamic_ncols=True, desc=cfg.name)
    window = _MetricWindow()
    grad_norm: torch.Tensor | None = None
    last_ckpt = best_ckpt = None
    t_window, steps_in_window, paused_s = time.perf_counter(), 0, 0.0
    log.info(
        "training %s: steps %d -> %d, global batch %d = %d processes x %d micro x %d accumulation, device %s",
        cfg.name, start_step, cfg.steps, cfg.global_batch_size, world, micro_bs, cfg.grad_accum_steps, device,
    )  # fmt: skip

    done, stopped = start_step, False
    with _StopOnSignal() as stopper:
        model.train()
        for step in range(start_step, cfg.steps):
            lr = lr_at(step, cfg.optim, cfg.schedule, cfg.steps)
            for group in optimizer.param_groups:
                group["lr"] = lr
            micro_batches = [next(batches) for _ in range(cfg.grad_accum_steps)]
            loss_weights = _loss_weights(micro_batches, accelerator)
            for micro, batch in enumerate(micro_batches):
                if vlm_cache is not None:  # frozen VLM: features read from / written to the cache
                    batch["vlm_tokens"], batch["vlm_mask"] = vlm_cache.encode(batch["images"], batch["instruction"])
                batch = _to_device(batch, device)
                last_micro = micro == cfg.grad_accum_steps - 1
                with contextlib.nullcontext() if last_micro else accelerator.no_sync(model):
                    with autocast:
                        loss, metrics = model(batch)
                    accelerator.backward(loss * loss_weights[micro])
                window.add({"loss": loss, **{k: v for k, v in metrics.items() if k != "loss"}})
            if cfg.optim.grad_clip_norm > 0:
                grad_norm = accelerator.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip_norm)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            done = step + 1
            steps_in_window += 1
            bar.update(1)

            if done % cfg.log_every == 0 or done == cfg.steps:
                keys, means = window.means(device)
                means = accelerator.reduce(means, reduction="mean")
                dt = time.perf_counter() - t_window - paused_s  # evaluation / checkpoint time excluded
                latest.update({f"train/{k}": float(v) for k, v in zip(keys, means.cpu().tolist())})
                if not math.isfinite(latest["train/loss"]):
                    raise FloatingPointError(
                        f"the training loss is {latest['train/loss']} at step {done}; no checkpoint was written for "
                        "it. Lower --optim.lr, keep --optim.grad_clip_norm > 0 or try --mixed_precision=no, then "
                        "--resume from the last good checkpoint"
                    )
                latest["train/lr"] = lr
                if grad_norm is not None:
                    latest["train/grad_norm"] = float(grad_norm)
                latest["perf/samples_per_s"] = steps_in_window * cfg.global_batch_size / max(dt, 1e-9)
                latest["perf/s_per_step"] = dt / steps_in_window
                if logger is not None:
                    logger.log(dict(latest), done)
                bar.set_postfix(loss=f"{latest['train/loss']:.4g}", lr=f"{lr:.2e}", sps=f"{latest['perf/samples_per_s']:.1f}")
                if is_main and not progress:  # no bar: the same figures as a log line
                    log.info("step %d/%d  loss %.4g  lr %.2e  %.1f samples/s", done, cfg.steps, latest["train/loss"], lr,
                             latest["perf/samples_per_s"])
                window.reset()
                t_window, steps_in_window, paused_s = time.perf_counter(), 0, 0.0

            t_pause = time.perf_counter()
            if eval_fn is not None and cfg.eval_every and done % cfg.eval_every == 0:
                results = _run_eval(eval_fn, accelerator.unwrap_model(model), done) if is_main else {}
                latest.update({f"eval/{k}": float(v) for k, v in results.items()})
                if logger is not None and results:
                    logger.log({f"eval/{k}": float(v) for k, v in results.items()}, done)
                accelerator.wait_for_everyone()

            stop = stopper.requested
            if world > 1:  # every process must agree to stop at the same step
                if stop:
                    accelerator.set_trigger()
                stop = accelerator.check_trigger()

            if done % cfg.ckpt_every == 0 or done == cfg.steps or stop:
                rng_states = gather_object([capture_rng_state()])
                if is_main:
                    value = latest.get(cfg.best_metric)
                    improved = value is not None and (
                        "value" not in best
                        or (value < best["value"] if cfg.best_mode == "min" else value > best["value"])
                    )
                    if improved:
                        best = {"metric": cfg.best_metric, "mode": cfg.best_mode, "value": value, "step": done}
                    state = {
                        "step": done,
                        "world_size": world,
                        "global_batch_size": cfg.global_batch_size,
                        "data_position": sampler.data_position(done),
                        "scheduler": {"next_lr": lr_at(done, cfg.optim, cfg.schedule, cfg.steps), "last_lr": lr},
                        "best": best,
                        "metrics": latest,
                    }
                    last_ckpt = write_checkpoint(
                        ckpt_root,
                        done,
                        policy=_WithProcessor(accelerator.unwrap_model(model), processor),
                        optimizer_state=optimizer.state_dict(),
                        rng_states=rng_states,
                        state=state,
                        train_config=cfg_dict,
                    )
                    point_link(ckpt_root, "last", last_ckpt)
                    if improved:
                        point_link(ckpt_root, "best", last_ckpt)
                    prune_checkpoints(ckpt_root, cfg.keep_last_n)
                    log.info("saved checkpoint %s", last_ckpt)
                accelerator.wait_for_everyone()
            paused_s += time.perf_counter() - t_pause
            if stop:
                log.warning("stopped by a signal after step %d (checkpoint written); continue with --resume", done)
                stopped = True
                break

    bar.close()
    if logger is not None:
        logger.close()
    if (ckpt_root / "best").is_symlink():
        best_ckpt = (ckpt_root / "best").resolve()
    if last_ckpt is None and (ckpt_root / "last").is_symlink():
        last_ckpt = (ckpt_root / "last").resolve()
    return TrainResult(
        step=done,
        stopped_early=stopped,
        run_dir=run_dir,
        last_checkpoint=last_ckpt,
        best_checkpoint=best_ckpt,
        metrics=latest,
        policy=accelerator.unwrap_model(model),
    )


def _valid_steps(batch: Any) -> float:
    """Valid (unpadded) chunk steps of a collated batch: the count its policy's loss is averaged over."""
    pad = batch.get("action_is_pad") if isinstance(batch, dict) else None
    return float((~pad).sum()) if isinstance(pad, torch.Tensor) else 1.0


def _loss_weights(micro_batches: list[Any], accelerator: Any) -> torch.Tensor:
    """Loss factor of each micro-batch of one optimiser step, ``(grad_accum_steps,)``.

    Policies average their loss over the valid chunk steps of their own micro-batch; gradient
    accumulation sums micro-batches and DDP averages processes. Weighting micro-batch ``m`` by
    ``world · n_m / N`` (``n_m`` its valid steps, ``N`` those of the whole global batch, all-reduced)
    makes the step's gradient that of one mean over every valid step of the global batch, as one
    process computes it, whatever the split. Without padding this is ``1 / grad_accum_steps``.
    """
    counts = torch.tensor([_valid_steps(b) for b in micro_batches], device=accelerator.device)
    total = counts.sum()
    if accelerator.num_processes > 1:
        total = accelerator.reduce(total, reduction="sum")
    return counts * accelerator.num_processes / total.clamp_min(1.0)


def _resume_path(ckpt_root: Path) -> Path:
    """``last``, or the newest complete checkpoint if a crash came between its rename and the link switch."""
    last = ckpt_root / "last"
    if last.exists():
        return last
    complete = list_checkpoints(ckpt_root)
    if complete:
        log.warning("%s is missing; resuming from the newest checkpoint %s", last, complete[-1])
        return complete[-1]
    return last  # load_training_state explains that there is nothing to resume


def _run_eval(eval_fn: EvalFn, policy: nn.Module, step: int) -> dict[str, float]:
    """Run ``eval_fn`` in eval mode, without gradients and without touching the training RNG streams."""
    py_state, np_state = random.getstate(), np.random.get_state()
    devices = [torch.cuda.current_device()] if torch.cuda.is_available() and torch.cuda.is_initialized() else []
    policy.eval()
    try:
        with torch.random.fork_rng(devices=devices), torch.no_grad():
            results = eval_fn(policy, step)
    finally:
        policy.train()
        random.setstate(py_state)
        np.random.set_state(np_state)
    if not isinstance(results, dict):
        raise ValueError(f"eval_fn must return a dict of floats, got {type(results).__name__}")
    log.info("eval at step %d: %s", step, {k: round(float(v), 4) for k, v in results.items()})
    return dict(results)
