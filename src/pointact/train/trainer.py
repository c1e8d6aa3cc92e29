"""The training loop, in parts: :class:`Trainer` (setup, step, logging, evaluation, checkpointing).

One explicit loop, in the spirit of nanoGPT's ``train.py``:

    for step in range(start, steps):                  # Trainer.run
        set lr(step)                                  # Trainer.step: warm-up + cosine
        for micro in range(grad_accum_steps):         # DDP syncs gradients on the last one
            loss, metrics = policy(batch)             # bf16 autocast; metrics stay device tensors
            backward(loss * weight[micro])            # valid steps of this micro-batch / global
        clip grad norm; optimizer.step()
        every log_every: Trainer.log (the only host read of the metrics), every eval_every:
        Trainer.evaluate (no grad), every ckpt_every: Trainer.checkpoint

The policy is anything with the :class:`~pointact.train.protocol.TrainablePolicy` members; it
encodes its own context (the frozen-VLM feature cache is attached to it, not driven from here).
What the trainer does for a CPU's sake (compute threads, the allocator, moving the data worker's
frame cache into this process) sits behind :class:`~pointact.train.cpu_tuning.CpuTuning`, which the
setup and :meth:`Trainer.step` call at named points; it changes the speed, never the numbers.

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
import functools
import logging
import math
import os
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
    LoadedCheckpoint,
    capture_rng_state,
    list_checkpoints,
    load_training_state,
    point_link,
    prune_checkpoints,
    remove_stale_tmp,
    restore_rng_state,
    write_checkpoint,
)
from pointact.train.config import TrainConfig, config_fingerprint, diff_dicts
from pointact.train.cpu_tuning import CpuTuning
from pointact.train.loggers import make_logger
from pointact.train.optim import build_optimizer, lr_at
from pointact.train.protocol import TrainablePolicy, check_trainable_policy
from pointact.train.sampler import GlobalBatchSampler, PositionSeededDataset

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
    policy: TrainablePolicy | None = None  # the trained (unwrapped) policy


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


_workers_released: Any = None  # multiprocessing.Event, set when this process exits (see _stop_signal_guard)


def _stop_signal_guard() -> functools.partial:
    """``worker_init_fn`` of the DataLoader workers: they outlive a SIGTERM / SIGUSR1 sent to the
    whole process group (SLURM, Kubernetes), until the training process itself exits.

    Why: a worker killed by the scheduler's signal makes PyTorch's SIGCHLD handler raise inside the
    checkpoint the trainer writes on that very signal, and the run exits without it. The trainer
    stops its workers itself (the DataLoader's shutdown); when this process exits, the event is set
    first (``atexit`` runs it before multiprocessing's exit handler), so the SIGTERM that
    multiprocessing then sends to any worker still alive ends it as before.
    """
    global _workers_released
    if _workers_released is None:
        import atexit
        import multiprocessing

        _workers_released = multiprocessing.Event()
        atexit.register(_workers_released.set)
    return functools.partial(_guard_worker_stop_signals, _workers_released)


def _guard_worker_stop_signals(released: Any, worker_id: int) -> None:
    def on_stop_signal(signum: int, frame: Any) -> None:
        if released.is_set():  # the training process is exiting and stops its workers: go
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        # else the scheduler signalled the group: the trainer checkpoints, then stops this worker

    for sig in _StopOnSignal.SIGNALS:
        signal.signal(sig, on_stop_signal)


def _log_cpu_precision(mixed_precision: str) -> None:
    """Say which precision a CPU run trains in and whether this CPU suits it: bf16 autocast without
    bf16 hardware (AMX-BF16 / AVX512-BF16) is emulated and several times slower than float32."""
    from pointact.cpu import cpu_has_fast_bf16, describe_cpu

    if mixed_precision != "bf16":
        log.info("training in float32 on %s", describe_cpu())
    elif cpu_has_fast_bf16():
        log.info("training under bf16 autocast on %s", describe_cpu())
    else:
        log.warning("training under bf16 autocast on %s: bf16 matmuls are emulated here and run several times "
                    "slower than float32; --mixed_precision=no trains in float32", describe_cpu())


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


def _with_processor(policy: TrainablePolicy, processor: Any) -> Any:
    """What a checkpoint saves: the policy with the run's processor as the inference object (its
    ``save_pretrained`` writes ``processor.json`` too), or the bare policy when the dataset has none."""
    if processor is None:
        return policy
    from pointact.data.inference import InferencePolicy

    return InferencePolicy(policy, processor)


class _MetricWindow:
    """Accumulates detached per-step metrics between log steps on the device (no host sync until read)."""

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


def train(cfg: TrainConfig, **options: Any) -> TrainResult:
    """Train ``cfg``; returns when ``cfg.steps`` optimiser steps are done: ``Trainer(cfg, **options).run()``.

    ``options``: ``resume``, ``resume_from``, ``policy``, ``dataset``, ``collate_fn``, ``eval_fn``,
    ``progress``, see :class:`Trainer`.
    """
    return Trainer(cfg, **options).run()


class Trainer:
    """One training run of ``cfg`` in parts; :func:`train` is ``Trainer(...).run()``.

    The constructor is the setup (resume point, data, policy, optimiser, RNG streams, logger), in
    an order that exact resume depends on; :meth:`step` is one optimiser step without any host
    synchronisation; :meth:`log`, :meth:`evaluate` and :meth:`checkpoint` run after the steps
    their intervals name.

    Args:
        cfg: the run configuration.
        resume: continue from ``<run_dir>/checkpoints/last`` (or ``resume_from``).
        policy: a policy instance to train instead of ``make_policy(cfg.policy)``; an ``nn.Module``
            with the :class:`~pointact.train.protocol.TrainablePolicy` members (every
            ``pointact.policy.Policy`` has them).
        dataset / collate_fn: a map-style dataset of samples and its collate function, instead of
            the ones built from ``cfg.data``.
        eval_fn: periodic evaluation hook (see :data:`EvalFn`), every ``cfg.eval_every`` steps.
        progress: show the progress bar (main process only); without it, a log line every ``cfg.log_every`` steps.

    Without ``resume``, a run directory that already holds checkpoints is refused (nothing is
    overwritten); with it, a checkpoint of another configuration is refused.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        *,
        resume: bool = False,
        resume_from: str | Path | None = None,
        policy: TrainablePolicy | None = None,
        dataset: Any = None,
        collate_fn: Callable | None = None,
        eval_fn: EvalFn | None = None,
        progress: bool = True,
    ) -> None:
        self.cfg, self.eval_fn, self.progress = cfg, eval_fn, progress
        self.accelerator = acc = _make_accelerator(cfg)
        self.rank, self.world = acc.process_index, acc.num_processes
        self.is_main, self.device = acc.is_main_process, acc.device
        self.micro_batch_size = cfg.per_process_batch_size(self.world)  # refuses an indivisible global batch first
        self.cpu_tuning = CpuTuning(cfg, world=self.world, is_main=self.is_main)  # threads, allocator
        self.run_dir = cfg.run_dir
        self.ckpt_root = self.run_dir / "checkpoints"
        self.cfg_dict = cfg.to_dict()
        self.loaded = self._resume_point(resume, resume_from)
        self.start_step = int(self.loaded.state["step"]) if self.loaded else 0
        self._open_run_dir()

        seed_everything(cfg.seed)  # identical initial weights on every process
        stats = None
        if dataset is None:
            dataset, built_collate, stats = build_training_data(cfg)
            collate_fn = collate_fn or built_collate
        self.processor = getattr(dataset, "processor", None)
        if self.processor is None and self.is_main:
            log.warning("the dataset has no processor: checkpoints get no processor.json, and evaluation / serving "
                        "will rebuild it from train_config.json; build the dataset with pointact.data.make_dataset")
        self.policy = self._build_policy(policy, dataset, stats)
        self.model, self.optimizer = acc.prepare(self.policy, self._build_optimizer())
        self.dataset, self.collate_fn = dataset, collate_fn
        self.cpu_tuning.plan(dataset)  # the warm step and the frame-cache handoff, before the worker starts
        self._build_batches(self.start_step, cfg.num_workers)
        self.cpu_tuning.start_at(self.start_step)
        self._seed_model_rng()
        self._build_reporting()

    # ------------------------------------------------------------------------------ setup parts
    def _resume_point(self, resume: bool, resume_from: str | Path | None) -> LoadedCheckpoint | None:
        """The checkpoint to continue (read-only: nothing on disk changes before this succeeds), or None."""
        if resume or resume_from is not None:
            loaded = load_training_state(Path(resume_from) if resume_from is not None else _resume_path(self.ckpt_root))
            diffs = diff_dicts(config_fingerprint(loaded.train_config), config_fingerprint(self.cfg_dict))
            if diffs:
                raise CheckpointError(
                    f"checkpoint {loaded.path} was written by another configuration:\n  "
                    + "\n  ".join(diffs[:20])
                    + "\nresume with the same experiment and overrides, or start a new run in another --output_dir"
                )
            return loaded
        if list_checkpoints(self.ckpt_root):
            raise ValueError(
                f"{self.ckpt_root} already holds checkpoints; pass --resume to continue that run, or choose another "
                "--output_dir (nothing was overwritten)"
            )
        return None

    def _open_run_dir(self) -> None:
        """Check the resume step, then (main process) clear interrupted writes and write ``train_config.json``."""
        if self.start_step > self.cfg.steps:
            raise ValueError(
                f"checkpoint is at step {self.start_step}, beyond steps={self.cfg.steps}; raise --steps to continue"
            )
        self.accelerator.wait_for_everyone()
        if self.is_main:
            remove_stale_tmp(self.ckpt_root)
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / "train_config.json").write_text(self.cfg.to_json())

    def _build_policy(self, policy: TrainablePolicy | None, dataset: Any, stats: dict[str, Any] | None) -> Any:
        """The policy on the device: built (or given), with the data's statistics, ``init_from``, the
        VLM feature cache and, when resuming, the checkpoint's weights."""
        cfg = self.cfg
        if policy is None:
            from pointact.policy import make_policy

            policy = make_policy(_policy_config_for_training(cfg))
        else:
            check_trainable_policy(policy)
            if cfg.gradient_checkpointing:
                policy.gradient_checkpointing_enable()
        if stats is not None and self.loaded is None:
            if policy.uses_feat_stats:
                from pointact.data import compute_feature_stats

                stats = {**stats, "feat": compute_feature_stats(dataset)}
            policy.set_norm_stats(stats)
        if cfg.init_from and self.loaded is None:  # fine-tuning: after the new data's statistics are set
            from pointact.train.init_from import init_from_checkpoint

            report = init_from_checkpoint(policy, cfg.init_from, train_config=self.cfg_dict, reinit=cfg.init_reinit)
            if self.is_main:
                report.write(self.run_dir)
        cache_dir = cfg.vlm_cache_path
        if cache_dir is not None:  # frozen VLM: the policy reads its training features through the cache
            policy.attach_vlm_feature_cache(cache_dir)
        if self.loaded is not None:
            try:
                policy.load_checkpoint_weights(self.loaded.path)
            except ValueError as exc:
                raise CheckpointError(
                    f"cannot resume from {self.loaded.path}: {exc}; resume from an older checkpoint (pass its "
                    "directory) or with the config that wrote it"
                ) from exc
        return policy.to(self.device)

    def _build_optimizer(self) -> torch.optim.Optimizer:
        """AdamW over the policy's trainable parameters, with the checkpoint's state when resuming."""
        optimizer = build_optimizer(self.policy, self.cfg.optim)
        if self.loaded is not None:
            try:
                optimizer.load_state_dict(self.loaded.optimizer)
            except (ValueError, KeyError, RuntimeError) as exc:
                raise CheckpointError(f"optimizer state of {self.loaded.path} does not fit this policy: {exc}") from exc
        return optimizer

    def _build_batches(self, start_step: int, num_workers: int) -> None:
        """``self.sampler`` (the data position of every step from ``start_step``) and ``self.batches``
        (this process's micro-batches, built by ``num_workers`` worker processes or, with 0, here)."""
        cfg = self.cfg
        self.sampler = GlobalBatchSampler(
            len(self.dataset),
            cfg.global_batch_size,
            world_size=self.world,
            rank=self.rank,
            grad_accum_steps=cfg.grad_accum_steps,
            seed=cfg.seed,
            start_step=start_step,
        )
        loader = DataLoader(
            PositionSeededDataset(self.dataset, cfg.seed),
            batch_sampler=self.sampler,
            collate_fn=self.collate_fn,
            num_workers=num_workers,
            pin_memory=self.device.type == "cuda",
            persistent_workers=num_workers > 0,
            worker_init_fn=_stop_signal_guard() if num_workers > 0 else None,
        )
        self.batches: Iterator = iter(loader)
        self.loader_workers = num_workers

    def _build_batches_here(self, step: int) -> None:
        """From ``step`` on, build the batches in this process (the dataset serves every frame from the
        cache it adopted; the same batches: the data order and every sample's randomness are functions
        of the step) and stop the worker."""
        worker_batches = self.batches
        with torch.random.fork_rng(devices=[]):  # a new loader draws its base seed: keep the model's RNG stream
            self._build_batches(step, num_workers=0)
        shutdown = getattr(worker_batches, "_shutdown_workers", None)
        if shutdown is not None:
            shutdown()
        if self.is_main:
            log.info("step %d: the data worker's frame cache moved into the training process; batches are built "
                     "here from now on", step)

    def _seed_model_rng(self) -> None:
        """RNG streams of model-side randomness (dropout, noise, shuffled orders): the checkpoint's, or fresh."""
        loaded = self.loaded
        if loaded is not None and len(loaded.rng) == self.world:
            restore_rng_state(loaded.rng[self.rank])
            return
        if loaded is not None:
            log.warning(
                "checkpoint was written by %d processes, resuming on %d: data order stays exact, RNG streams are "
                "re-seeded",
                len(loaded.rng),
                self.world,
            )
        seed_everything(self.cfg.seed * 1000 + self.rank + 7919 * self.start_step)

    def _build_reporting(self) -> None:
        """Best / latest metrics, the logger (main process), autocast, progress bar, metric window."""
        cfg = self.cfg
        self.best: dict[str, Any] = dict(self.loaded.state.get("best", {})) if self.loaded else {}
        self.latest: dict[str, float] = {}
        self.logger = (
            make_logger(cfg.logger, self.run_dir, name=cfg.name, config=self.cfg_dict, project=cfg.wandb_project)
            if self.is_main
            else None
        )
        self.autocast = (
            torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
            if cfg.mixed_precision == "bf16"
            else contextlib.nullcontext()
        )
        if self.device.type == "cpu" and self.is_main:
            _log_cpu_precision(cfg.mixed_precision)
        from tqdm.auto import tqdm

        self.bar = tqdm(total=cfg.steps, initial=self.start_step, disable=not (self.is_main and self.progress),
                        dynamic_ncols=True, desc=cfg.name)
        self.window = _MetricWindow()
        self.grad_norm: torch.Tensor | None = None  # of the last step, a device tensor until logged
        self.last_ckpt: Path | None = None
        self._restart_window()

    def _restart_window(self) -> None:
        """Start a new timing window (evaluation / checkpoint time inside it is subtracted)."""
        self.t_window, self.steps_in_window, self.paused_s = time.perf_counter(), 0, 0.0

    # ------------------------------------------------------------------------------ the loop
    def run(self) -> TrainResult:
        """Optimiser steps from the resume point to ``cfg.steps``; stops early (with a checkpoint) on a signal."""
        cfg = self.cfg
        log.info(
            "training %s: steps %d -> %d, global batch %d = %d processes x %d micro x %d accumulation, device %s",
            cfg.name, self.start_step, cfg.steps, cfg.global_batch_size, self.world,
            self.micro_batch_size, cfg.grad_accum_steps, self.device,
        )  # fmt: skip
        done, stopped = self.start_step, False
        with _StopOnSignal() as stopper:
            self.model.train()
            for step in range(self.start_step, cfg.steps):
                lr = self.step(step)
                done = step + 1
                if done % cfg.log_every == 0 or done == cfg.steps:
                    self.log(done, lr)
                t_pause = time.perf_counter()
                if self.eval_fn is not None and cfg.eval_every and done % cfg.eval_every == 0:
                    self.evaluate(done)
                stop = self._agree_to_stop(stopper.requested)
                if done % cfg.ckpt_every == 0 or done == cfg.steps or stop:
                    self.checkpoint(done, lr)
                self.paused_s += time.perf_counter() - t_pause
                if stop:
                    log.warning("stopped by a signal after step %d (checkpoint written); continue with --resume", done)
                    stopped = True
                    break
        return self._finish(done, stopped)

    def step(self, step: int) -> float:
        """Optimiser step ``step`` (0-based) over ``grad_accum_steps`` micro-batches; returns its learning rate.

        Reads nothing back from the device: the metrics go into the window as tensors.
        """
        cfg, acc = self.cfg, self.accelerator
        if self.cpu_tuning.before_step(step):  # the worker's frame cache moved into this process
            self._build_batches_here(step)
        lr = lr_at(step, cfg.optim, cfg.schedule, cfg.steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        micro_batches = [next(self.batches) for _ in range(cfg.grad_accum_steps)]
        loss_weights = _loss_weights(micro_batches, acc)
        for micro, batch in enumerate(micro_batches):
            batch = _to_device(batch, self.device)
            last_micro = micro == cfg.grad_accum_steps - 1
            with contextlib.nullcontext() if last_micro else acc.no_sync(self.model):
                with self.autocast:
                    loss, metrics = self.model(batch)
                acc.backward(loss * loss_weights[micro])
            self.window.add({"loss": loss, **{k: v for k, v in metrics.items() if k != "loss"}})
        if cfg.optim.grad_clip_norm > 0:
            self.grad_norm = acc.clip_grad_norm_(self.model.parameters(), cfg.optim.grad_clip_norm)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.steps_in_window += 1
        self.bar.update(1)
        return lr

    def log(self, done: int, lr: float) -> None:
        """Average the window over steps and processes, read it on the host (the one sync), log it."""
        cfg = self.cfg
        keys, means = self.window.means(self.device)
        means = self.accelerator.reduce(means, reduction="mean")
        dt = time.perf_counter() - self.t_window - self.paused_s  # evaluation / checkpoint time excluded
        latest = self.latest
        latest.update({f"train/{k}": float(v) for k, v in zip(keys, means.cpu().tolist())})
        if not math.isfinite(latest["train/loss"]):
            raise FloatingPointError(
                f"the training loss is {latest['train/loss']} at step {done}; no checkpoint was written for "
                "it. Lower --optim.lr, keep --optim.grad_clip_norm > 0 or try --mixed_precision=no, then "
                "--resume from the last good checkpoint"
            )
        latest["train/lr"] = lr
        if self.grad_norm is not None:
            latest["train/grad_norm"] = float(self.grad_norm)
        latest["perf/samples_per_s"] = self.steps_in_window * cfg.global_batch_size / max(dt, 1e-9)
        latest["perf/s_per_step"] = dt / self.steps_in_window
        if self.logger is not None:
            self.logger.log(dict(latest), done)
        self.bar.set_postfix(loss=f"{latest['train/loss']:.4g}", lr=f"{lr:.2e}", sps=f"{latest['perf/samples_per_s']:.1f}")
        if self.is_main and not self.progress:  # no bar: the same figures as a log line
            log.info("step %d/%d  loss %.4g  lr %.2e  %.1f samples/s", done, cfg.steps, latest["train/loss"], lr,
                     latest["perf/samples_per_s"])
        self.window.reset()
        self._restart_window()

    def evaluate(self, done: int) -> None:
        """``eval_fn`` on the main process (the others wait); its results are logged with an ``eval/`` prefix."""
        acc = self.accelerator
        results = _run_eval(self.eval_fn, acc.unwrap_model(self.model), done) if self.is_main else {}
        self.latest.update({f"eval/{k}": float(v) for k, v in results.items()})
        if self.logger is not None and results:
            self.logger.log({f"eval/{k}": float(v) for k, v in results.items()}, done)
        acc.wait_for_everyone()

    def _agree_to_stop(self, requested: bool) -> bool:
        """Whether to stop after this step: every process must agree to stop at the same one."""
        if self.world == 1:
            return requested
        if requested:
            self.accelerator.set_trigger()
        return self.accelerator.check_trigger()

    def checkpoint(self, done: int, lr: float) -> None:
        """Write checkpoint ``done`` (main process; every process's RNG states), move ``last`` / ``best``, prune."""
        from accelerate.utils import gather_object

        cfg, acc = self.cfg, self.accelerator
        rng_states = gather_object([capture_rng_state()])
        if self.is_main:
            value = self.latest.get(cfg.best_metric)
            best = self.best
            improved = value is not None and (
                "value" not in best or (value < best["value"] if cfg.best_mode == "min" else value > best["value"])
            )
            if improved:
                self.best = {"metric": cfg.best_metric, "mode": cfg.best_mode, "value": value, "step": done}
            state = {
                "step": done,
                "world_size": self.world,
                "global_batch_size": cfg.global_batch_size,
                "data_position": self.sampler.data_position(done),
                "scheduler": {"next_lr": lr_at(done, cfg.optim, cfg.schedule, cfg.steps), "last_lr": lr},
                "best": self.best,
                "metrics": self.latest,
            }
            self.last_ckpt = write_checkpoint(
                self.ckpt_root,
                done,
                policy=_with_processor(acc.unwrap_model(self.model), self.processor),
                optimizer_state=self.optimizer.state_dict(),
                rng_states=rng_states,
                state=state,
                train_config=self.cfg_dict,
            )
            point_link(self.ckpt_root, "last", self.last_ckpt)
            if improved:
                point_link(self.ckpt_root, "best", self.last_ckpt)
            prune_checkpoints(self.ckpt_root, cfg.keep_last_n)
            log.info("saved checkpoint %s", self.last_ckpt)
        acc.wait_for_everyone()

    def _finish(self, done: int, stopped: bool) -> TrainResult:
        self.bar.close()
        if self.logger is not None:
            self.logger.close()
        best_ckpt = (self.ckpt_root / "best").resolve() if (self.ckpt_root / "best").is_symlink() else None
        last_ckpt = self.last_ckpt
        if last_ckpt is None and (self.ckpt_root / "last").is_symlink():
            last_ckpt = (self.ckpt_root / "last").resolve()
        return TrainResult(
            step=done,
            stopped_early=stopped,
            run_dir=self.run_dir,
            last_checkpoint=last_ckpt,
            best_checkpoint=best_ckpt,
            metrics=self.latest,
            policy=self.accelerator.unwrap_model(self.model),
        )


def _make_accelerator(cfg: TrainConfig) -> Any:
    """The run's ``accelerate.Accelerator`` (DDP options and collective timeout from ``cfg``)."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs, InitProcessGroupKwargs

    return Accelerator(
        cpu=cfg.cpu,
        mixed_precision="no",  # autocast is explicit (Trainer.autocast)
        kwargs_handlers=[
            DistributedDataParallelKwargs(find_unused_parameters=cfg.find_unused_parameters),
            InitProcessGroupKwargs(timeout=datetime.timedelta(seconds=cfg.dist_timeout_s)),
        ],
    )


def _valid_steps(batch: Any) -> torch.Tensor:
    """Valid (unpadded) chunk steps of a collated batch, int64 ``()``: the count its policy's loss is averaged over."""
    pad = batch.get("action_is_pad") if isinstance(batch, dict) else None
    return (~pad).sum() if isinstance(pad, torch.Tensor) else torch.tensor(1)


def _loss_weights(micro_batches: list[Any], accelerator: Any) -> torch.Tensor:
    """Loss factor of each micro-batch of one optimiser step, ``(grad_accum_steps,)``.

    Policies average their loss over the valid chunk steps of their own micro-batch; gradient
    accumulation sums micro-batches and DDP averages processes. Weighting micro-batch ``m`` by
    ``world · n_m / N`` (``n_m`` its valid steps, ``N`` those of the whole global batch, all-reduced)
    makes the step's gradient that of one mean over every valid step of the global batch, as one
    process computes it, whatever the split. Without padding this is ``1 / grad_accum_steps``.
    """
    counts = torch.stack([_valid_steps(b) for b in micro_batches]).to(accelerator.device, torch.float32)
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


def _run_eval(eval_fn: EvalFn, policy: Any, step: int) -> dict[str, float]:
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
