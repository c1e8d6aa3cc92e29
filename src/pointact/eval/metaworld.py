"""The Meta-World runner of :func:`pointact.eval.evaluate`: the embedded suite, on a CPU.

Episodes run in waves of ``protocol.parallel_envs`` simulators per task in lockstep
(:func:`pointact.eval.rollout.run_episodes`). A checkpoint acts through the control
:func:`pointact.eval.control.checkpoint_control` chooses for it: its own per-env chunk queue (one
batched ``predict_action_chunk`` serves every env that replans, cameras render only at replanning
steps) or keyframe control. Evaluation seeds start at :data:`pointact.envs.metaworld.EVAL_SEED_BASE`
and never overlap the training seeds of :mod:`pointact.envs.metaworld.collect`;
:data:`pointact.envs.metaworld.METAWORLD_PROTOCOL` is the protocol ``pointact.envs.metaworld``
registers, of ``pointact eval`` and ``pointact demo`` alike.

Outputs in ``out_dir`` (:mod:`pointact.eval.results`): ``results.json``, ``success.png`` and a few
rollout GIFs in ``videos/``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pointact.envs.base import EnvSpec, EvalProtocol
from pointact.envs.metaworld import (
    EVAL_SEED_BASE,
    MetaWorldEnv,
    MetaWorldEnvConfig,
    all_task_names,
    canonical_task_name,
)
from pointact.eval.keyframe import METAWORLD_MAX_KEYFRAMES
from pointact.eval.rollout import Wave, evaluate_episodes, waves_by_task, work_waves
from pointact.eval.shard import Shard, shard_block

logger = logging.getLogger(__name__)

__all__ = ["ExpertActor", "load_env_config", "run_metaworld"]

#: An optional file beside a checkpoint (or in its run directory) with the env settings it was trained
#: with, for checkpoints whose training store is gone: a JSON object of ``MetaWorldEnvConfig`` fields.
#: pointact never writes it; the settings normally come from the store's collection record.
ENV_CONFIG_NAME = "metaworld_env.json"
#: The results chart's title.
CHART_TITLE = "Meta-World success rate (95% Wilson CI)"


class ExpertActor:
    """Meta-World's scripted experts as an actor (a reference / harness check): one action per
    step from each env's privileged state (no rendering)."""

    def __init__(self) -> None:
        self._experts: dict[str, Any] = {}

    def reset(self, num_envs: int) -> None:
        pass

    def act(self, observations: Sequence[dict], envs: Sequence[MetaWorldEnv]) -> np.ndarray:
        from metaworld.policies import ENV_POLICY_MAP

        out = np.zeros((len(envs), MetaWorldEnv.action_dim), np.float32)
        for i in observations.active if hasattr(observations, "active") else range(len(envs)):
            env = envs[i]
            expert = self._experts.setdefault(env.task, ENV_POLICY_MAP[f"{env.task}-v3"]())
            out[i] = np.clip(expert.get_action(env.expert_obs), -1, 1)
        return out

    def episode_info(self, env_index: int) -> dict[str, Any]:
        return {}


def run_metaworld(policy: str | Path | Any, spec: EnvSpec, tasks: Sequence[str] | None, protocol: EvalProtocol, *,
                  env_config: MetaWorldEnvConfig | None = None, out_dir: str | Path | None = None,
                  device: str = "cpu", progress: bool = True, workers: int = 1, max_keyframes: int = METAWORLD_MAX_KEYFRAMES,
                  label: str = "policy", shard: Shard | None = None,
                  **extra: Any) -> dict[str, Any]:
    """Evaluate a checkpoint directory, or an actor (:class:`pointact.eval.rollout.Actor`, e.g.
    :class:`ExpertActor`, in this process under ``label``), on Meta-World ``tasks`` (``["all"]``: the 50).

    ``env_config``: simulator / camera settings, default the checkpoint's training settings
    (:func:`load_env_config`); they must render the processor's cameras at the recorded size, and
    ``max_episode_steps`` becomes ``protocol.max_steps`` when that is set. ``workers > 1`` spreads
    the tasks over that many processes (each loads the checkpoint, one torch thread, its own
    simulators; a task's waves stay together, so every episode sees the same seeds and batches as
    in one process): a deterministic policy (the regression and classification heads) gives the
    results of one process at one thread, bit for bit. A sampling policy's draws start from each
    task's first seed there (``torch.manual_seed``), so they do not depend on which worker ran the
    task. A classification-head checkpoint runs with keyframe control (``max_keyframes``
    predictions per episode at most; its results get :func:`pointact.eval.keyframe.add_keyframe_stats`).
    ``shard``: only its waves of the work list (:func:`pointact.eval.rollout.work_waves`, each with
    the seeds of the unsharded run), its results with the ``shard`` block of :mod:`pointact.eval.shard`.
    """
    tasks = list(tasks or spec.tasks)
    if tasks == ["all"]:
        tasks = all_task_names()
    if not isinstance(policy, (str, Path)):
        if workers != 1:
            raise ValueError("an actor runs in this process (workers=1); pass a checkpoint directory to use workers")
        return _run_actor(policy, tasks, protocol, env=env_config, out_dir=out_dir, progress=progress, label=label,
                          shard=shard, **extra)
    from pointact.data.inference import InferencePolicy
    from pointact.eval.control import checkpoint_control

    path = Path(policy)
    model = InferencePolicy.from_checkpoint(path, device=device)
    control = checkpoint_control(model, n_action_steps=protocol.n_action_steps, max_keyframes=max_keyframes)
    env_cfg = env_config or load_env_config(path)
    model.processor.check_render(env_cfg.cameras, env_cfg.image_size, "the evaluation env (metaworld_env.json)")
    results = _run_checkpoint(path, control.make_actor, tasks, protocol, env=env_cfg, workers=workers, model=model,
                              out_dir=out_dir, device=device, progress=progress, label=control.label, shard=shard,
                              **control.results, **extra)
    if control.kind == "keyframe":
        from pointact.eval.keyframe import finish_keyframe_results

        finish_keyframe_results(results, out_dir)
    return results


def _run_setup(tasks: Sequence[str] | str, protocol: EvalProtocol, env: MetaWorldEnvConfig | None
               ) -> tuple[list[str], EvalProtocol, MetaWorldEnvConfig, dict[str, Any]]:
    """Canonical task names, the protocol with the env's step limit, the env config and the ``env`` block."""
    tasks = [canonical_task_name(t) for t in ([tasks] if isinstance(tasks, str) else tasks)]
    if not tasks:
        raise ValueError("tasks must name at least one Meta-World task")
    if protocol.first_seed < EVAL_SEED_BASE:
        raise ValueError(f"evaluation seeds must start at >= EVAL_SEED_BASE={EVAL_SEED_BASE} (training uses lower "
                         f"seeds), got first_seed={protocol.first_seed}")
    env_cfg = env or MetaWorldEnvConfig()
    if protocol.max_steps is not None:
        env_cfg = replace(env_cfg, max_episode_steps=protocol.max_steps)
    protocol = replace(protocol, max_steps=env_cfg.max_episode_steps)
    block = {"benchmark": "metaworld", **{k: v for k, v in asdict(env_cfg).items() if k != "task"}}
    return tasks, protocol, env_cfg, block


@dataclass
class _EnvOfTask:
    """A picklable ``make_env(task)``: a Meta-World env of ``task`` with the settings ``env_cfg``."""

    env_cfg: MetaWorldEnvConfig

    def __call__(self, task: str) -> MetaWorldEnv:
        return MetaWorldEnv(replace(self.env_cfg, task=task))


def _shard_waves(tasks: Sequence[str], protocol: EvalProtocol, shard: Shard | None, checkpoint: str | Path | None,
                 extra: dict[str, Any]) -> list[Wave]:
    """The waves to run: the work list's, or ``shard``'s part of it (its ``shard`` block put into ``extra``)."""
    work = work_waves(tasks, protocol)
    if shard is None:
        return work
    extra["shard"] = shard_block(shard, [w.keys() for w in work], checkpoint, chart_title=CHART_TITLE)
    return shard.select(work)


def _run_actor(actor: Any, tasks: Sequence[str], protocol: EvalProtocol, *, env: MetaWorldEnvConfig | None = None,
               out_dir: str | Path | None = None, progress: bool = True, label: str = "policy",
               n_action_steps: int | None = None, shard: Shard | None = None, checkpoint: str | None = None,
               **extra: Any) -> dict[str, Any]:
    """``actor`` on ``tasks`` (``shard``: its part) in this process; the results, also written to
    ``out_dir`` when given."""
    tasks, protocol, env_cfg, block = _run_setup(tasks, protocol, env)
    waves = _shard_waves(tasks, protocol, shard, checkpoint, extra)
    if checkpoint is not None:
        extra["checkpoint"] = checkpoint
    return evaluate_episodes(_EnvOfTask(env_cfg), tasks, actor, protocol, env=block, out_dir=out_dir, label=label,
                             progress=progress, n_action_steps=n_action_steps, chart_title=CHART_TITLE, waves=waves,
                             **extra)


def load_env_config(checkpoint: str | Path, default: MetaWorldEnvConfig | None = None) -> MetaWorldEnvConfig:
    """The camera / image settings a checkpoint was trained with, else ``default``.

    Looked up in order: ``metaworld_env.json`` in the checkpoint directory or its run directory
    (two levels up), then the collection settings recorded in the training episode store
    (``train_config.json`` -> ``data.root``; a relative root is tried against the working
    directory, then against the checkpoint's parent directories: the directory training ran
    from, when the run is evaluated from elsewhere).
    """
    path = Path(checkpoint)
    for cand in (path / ENV_CONFIG_NAME, path.resolve().parent.parent / ENV_CONFIG_NAME):
        if cand.is_file():
            return _env_from_dict(json.loads(cand.read_text()))
    from pointact.train.config import training_store

    store = training_store(path)
    if store is not None:
        from pointact.data.store import EpisodeStore

        env = EpisodeStore(store).summary()["metadata"].get("extra", {}).get("collect", {}).get("env")
        if env:
            return _env_from_dict(env)
    elif (path / "train_config.json").is_file():
        logger.warning("%s: its training store (data.root of train_config.json) is not found from %s or the "
                       "checkpoint's parent directories; evaluating with %s", path, Path.cwd(),
                       "the given env settings" if default else "the default Meta-World env settings")
    return default or MetaWorldEnvConfig()


def _env_from_dict(d: dict[str, Any]) -> MetaWorldEnvConfig:
    """The recorded env settings (any task: the evaluation sets its own) as a config."""
    from pointact.config_io import from_dict

    return from_dict(MetaWorldEnvConfig, {k: v for k, v in d.items() if k != "task"}, where="env")


# ------------------------------------------------------------------------------ worker processes
@dataclass
class _TaskWorker:
    """Runs a task's waves ``(task, task_index, protocol, record_videos, waves)`` with the actor
    ``make_actor(checkpoint)`` (a :class:`pointact.envs.pool.WorkerPool` worker: one torch thread;
    the checkpoint is loaded with ``InferencePolicy.from_checkpoint`` in the worker process)."""

    checkpoint: str
    device: str
    make_actor: Callable[[Any], Any]
    env_cfg: MetaWorldEnvConfig
    actor: Any = field(default=None, repr=False)

    def setup(self) -> None:
        import torch

        from pointact.data.inference import InferencePolicy

        torch.set_num_threads(1)  # one core per worker; also the demo's in-process evaluation thread count
        self.actor = self.make_actor(InferencePolicy.from_checkpoint(self.checkpoint, device=self.device))

    def __call__(self, job: tuple[str, int, EvalProtocol, bool, list[Wave]]) -> list[Any]:
        import torch

        from pointact.eval.rollout import run_task_episodes

        task, task_index, protocol, record_videos, waves = job
        torch.manual_seed(waves[0].seeds[0])
        return run_task_episodes(_EnvOfTask(self.env_cfg), task, task_index, self.actor, protocol,
                                 record_videos=record_videos, waves=waves)

    def close(self) -> None:
        self.actor = None


def _run_checkpoint(checkpoint: Path, make_actor: Callable[[Any], Any], tasks: Sequence[str], protocol: EvalProtocol,
                    *, env: MetaWorldEnvConfig, workers: int, model: Any, out_dir: str | Path | None, device: str,
                    progress: bool, label: str, shard: Shard | None = None, **extra: Any) -> dict[str, Any]:
    """The actor ``make_actor(model)`` of a loaded checkpoint on ``tasks`` (``shard``: its waves), in
    this process or with the tasks spread over ``workers`` processes
    (:class:`pointact.envs.pool.WorkerPool`, task ``i`` of ``tasks`` with the seeds of index ``i``,
    its waves as in one process). ``extra`` goes into the results; both record ``checkpoint``,
    workers also ``workers``."""
    import time

    from tqdm.auto import tqdm

    from pointact.envs.pool import WorkerPool
    from pointact.eval.rollout import log_task_result, summarize_episodes

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    tasks, protocol, env_cfg, block = _run_setup(tasks, protocol, env)
    groups = waves_by_task(work_waves(tasks, protocol) if shard is None else shard.select(work_waves(tasks, protocol)))
    if workers == 1 or len(groups) <= 1:
        return _run_actor(make_actor(model), tasks, protocol, env=env_cfg, out_dir=out_dir, progress=progress,
                          label=label, checkpoint=str(checkpoint), shard=shard, **extra)
    _shard_waves(tasks, protocol, shard, checkpoint, extra)
    t0 = time.perf_counter()
    by_task: dict[str, list[Any]] = {}
    jobs = [(task, ti, protocol, out_dir is not None, waves) for (task, ti), waves in groups.items()]
    worker = _TaskWorker(str(checkpoint), device, make_actor, env_cfg)
    with WorkerPool(worker, min(workers, len(jobs))) as pool, \
            tqdm(total=sum(len(w.seeds) for ws in groups.values() for w in ws), desc=f"eval {label}", unit="ep",
                 disable=not progress) as bar:
        for (task, *_), records in pool.as_completed(jobs):
            by_task[task] = records
            log_task_result(task, records)
            bar.update(len(records))
    by_task = {task: by_task[task] for task, _ in groups}  # the given order, whatever finished first
    return summarize_episodes(by_task, protocol, env=block, out_dir=out_dir, label=label, chart_title=CHART_TITLE,
                              wall_s=time.perf_counter() - t0, checkpoint=str(checkpoint), workers=workers, **extra)
