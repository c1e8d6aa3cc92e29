"""Closed-loop evaluation on the embedded Meta-World suite: an adapter over :mod:`pointact.eval.rollout`.

Episodes run in waves of ``protocol.parallel_envs`` simulators per task in lockstep
(:func:`pointact.eval.rollout.run_episodes`); a checkpoint acts through its own per-env chunk
queue (:class:`~pointact.eval.rollout.ChunkActor`), so one batched ``predict_action_chunk`` serves
every env that replans, and cameras render only at replanning steps. Evaluation seeds start at
:data:`pointact.envs.metaworld.EVAL_SEED_BASE` and never overlap the training seeds of
:mod:`pointact.envs.collect`. :data:`METAWORLD_PROTOCOL` is the protocol of ``pointact eval`` and
``pointact demo`` alike.

Outputs in ``out_dir`` (:mod:`pointact.eval.results`): ``results.json``, ``success.png`` and a few
rollout GIFs in ``videos/``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from pointact.envs.metaworld import EVAL_SEED_BASE, MetaWorldEnv, MetaWorldEnvConfig, canonical_task_name
from pointact.eval.results import format_results_table
from pointact.eval.rollout import ChunkActor, EvalProtocol, evaluate_episodes

logger = logging.getLogger(__name__)

__all__ = [
    "METAWORLD_PROTOCOL",
    "ExpertActor",
    "evaluate_actor",
    "evaluate_checkpoint",
    "evaluate_metaworld",
    "format_results_table",
    "load_env_config",
]

#: The Meta-World benchmark protocol of ``pointact eval`` and ``pointact demo``: 20 episodes per
#: task on unseen seeds, 250 steps (Meta-World's own limit is 500; the experts need <= ~110 on the
#: demo tasks), 20 simulators in lockstep, the policy's own replanning horizon.
METAWORLD_PROTOCOL = EvalProtocol(episodes_per_task=20, max_steps=250, parallel_envs=20, first_seed=EVAL_SEED_BASE)

#: An optional file beside a checkpoint (or in its run directory) with the env settings it was trained
#: with, for checkpoints whose training store is gone: a JSON object of ``MetaWorldEnvConfig`` fields.
#: pointact never writes it; the settings normally come from the store's collection record.
ENV_CONFIG_NAME = "metaworld_env.json"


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


def evaluate_actor(actor: Any, tasks: Sequence[str], protocol: EvalProtocol = METAWORLD_PROTOCOL, *,
                   env: MetaWorldEnvConfig | None = None, out_dir: str | Path | None = None,
                   progress: bool = True, label: str = "policy", n_action_steps: int | None = None,
                   **extra: Any) -> dict[str, Any]:
    """Run ``actor`` (:class:`pointact.eval.rollout.Actor`) on Meta-World ``tasks`` under ``protocol``.

    ``env``: simulator / camera settings (``max_episode_steps`` becomes ``protocol.max_steps``
    when that is set). ``n_action_steps``: the executed steps per chunk, for the protocol block.
    Returns the results dict (:func:`pointact.eval.results.build_results`), also written to
    ``out_dir`` when given.
    """
    tasks, protocol, env_cfg, block = _run_setup(tasks, protocol, env)
    return evaluate_episodes(lambda task: MetaWorldEnv(replace(env_cfg, task=task)), tasks, actor, protocol,
                             env=block, out_dir=out_dir, label=label,
                             progress=progress, n_action_steps=n_action_steps,
                             chart_title="Meta-World success rate (95% Wilson CI)", **extra)


def load_env_config(checkpoint: str | Path, default: MetaWorldEnvConfig | None = None) -> MetaWorldEnvConfig:
    """The camera / image settings a checkpoint was trained with, else ``default``.

    Looked up in order: ``metaworld_env.json`` in the checkpoint directory or its run directory
    (two levels up), then the collection settings recorded in the training episode store
    (``train_config.json`` -> ``data.root``).
    """
    path = Path(checkpoint)
    for cand in (path / ENV_CONFIG_NAME, path.resolve().parent.parent / ENV_CONFIG_NAME):
        if cand.is_file():
            return _env_from_dict(json.loads(cand.read_text()))
    train_cfg = path / "train_config.json"
    if train_cfg.is_file():
        root = (json.loads(train_cfg.read_text()).get("data") or {}).get("root")
        if root and Path(root).is_dir():
            from pointact.data.store import EpisodeStore

            env = EpisodeStore(root).summary()["metadata"].get("extra", {}).get("collect", {}).get("env")
            if env:
                return _env_from_dict(env)
    return default or MetaWorldEnvConfig()


def _env_from_dict(d: dict[str, Any]) -> MetaWorldEnvConfig:
    """The recorded env settings (any task: the evaluation sets its own) as a config."""
    from pointact.config_io import from_dict

    return from_dict(MetaWorldEnvConfig, {k: v for k, v in d.items() if k != "task"}, where="env")


def evaluate_metaworld(checkpoint: str | Path, tasks: Sequence[str], protocol: EvalProtocol = METAWORLD_PROTOCOL, *,
                       env: MetaWorldEnvConfig | None = None, out_dir: str | Path | None = None,
                       device: str = "cpu", progress: bool = True, workers: int = 1) -> dict[str, Any]:
    """Load a checkpoint (policy + processor, ``pointact.data.InferencePolicy.from_checkpoint``) and evaluate it on Meta-World.

    ``env`` defaults to the checkpoint's training env settings (:func:`load_env_config`) and must
    render the processor's cameras at the recorded size. ``workers > 1`` spreads the tasks over
    that many processes (each loads the checkpoint, one torch thread, its own simulators; a task's
    waves stay together, so every episode sees the same seeds and batches as in one process): a
    deterministic policy (the regression and classification heads) gives the results of one
    process at one thread, bit for bit. A sampling policy's draws start from each task's first
    seed there (``torch.manual_seed``), so they do not depend on which worker ran the task.

    A checkpoint with the point-anchored classification head is evaluated with keyframe control
    (:func:`pointact.eval.keyframe.evaluate_keyframe_policy`, its results and ``control="keyframe"``).
    """
    from pointact.data.inference import InferencePolicy

    path = Path(checkpoint)
    model = InferencePolicy.from_checkpoint(path, device=device)
    if getattr(model.policy.config, "head", None) == "classification":
        from pointact.eval.keyframe import evaluate_keyframe_policy  # it builds on this module

        return evaluate_keyframe_policy(path, tasks, protocol, env=env, out_dir=out_dir, device=device,
                                        progress=progress, workers=workers, model=model)
    env_cfg = env or load_env_config(path)
    model.processor.check_render(env_cfg.cameras, env_cfg.image_size, "the evaluation env (metaworld_env.json)")
    n_exec = protocol.n_action_steps or model.processor.n_action_steps
    return evaluate_checkpoint(path, partial(ChunkActor, n_action_steps=n_exec), tasks, protocol, env=env_cfg,
                               workers=workers, model=model, out_dir=out_dir, device=device, progress=progress,
                               label=model.processor.policy_type, n_action_steps=n_exec)


# ------------------------------------------------------------------------------ worker processes
_WORKER: dict[str, Any] = {}


def _worker_init(checkpoint: str, device: str, make_actor: Callable[[Any], Any]) -> None:
    import torch

    from pointact.data.inference import InferencePolicy

    torch.set_num_threads(1)  # one core per worker; also the demo's in-process evaluation thread count
    _WORKER["actor"] = make_actor(InferencePolicy.from_checkpoint(checkpoint, device=device))


def _worker_task(job: tuple[str, int, EvalProtocol, MetaWorldEnvConfig, bool]) -> list[Any]:
    import torch

    from pointact.eval.rollout import run_task_episodes

    task, task_index, protocol, env_cfg, record_videos = job
    torch.manual_seed(protocol.task_seeds(task_index)[0])
    return run_task_episodes(lambda t: MetaWorldEnv(replace(env_cfg, task=t)), task, task_index, _WORKER["actor"],
                             protocol, record_videos=record_videos)


def evaluate_checkpoint(checkpoint: str | Path, make_actor: Callable[[Any], Any], tasks: Sequence[str] | str,
                        protocol: EvalProtocol, *, env: MetaWorldEnvConfig, workers: int = 1, model: Any = None,
                        out_dir: str | Path | None = None, device: str = "cpu", progress: bool = True,
                        label: str = "policy", **extra: Any) -> dict[str, Any]:
    """:func:`evaluate_actor` with the actor ``make_actor(policy)`` of a checkpoint, in this process
    or with the tasks spread over ``workers`` spawned processes.

    One process (``workers == 1`` or a single task): ``model`` (the loaded checkpoint, else it is
    loaded here) acts at the caller's torch threads. Workers: each loads the checkpoint
    (``InferencePolicy.from_checkpoint``), makes its actor with ``make_actor`` (a picklable callable: a
    module-level function or a ``partial`` of one), runs one torch thread and whole tasks (task
    ``i`` of ``tasks`` gets the seeds of index ``i``, its waves as in one process). ``extra`` goes
    into the results like :func:`evaluate_actor`'s; both record ``checkpoint``, workers also
    ``workers``.
    """
    import multiprocessing as mp
    import time
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm.auto import tqdm

    from pointact.eval.rollout import log_task_result, summarize_episodes

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    tasks, protocol, env_cfg, block = _run_setup(tasks, protocol, env)
    if workers == 1 or len(tasks) == 1:
        if model is None:
            from pointact.data.inference import InferencePolicy

            model = InferencePolicy.from_checkpoint(checkpoint, device=device)
        return evaluate_actor(make_actor(model), tasks, protocol, env=env_cfg, out_dir=out_dir, progress=progress,
                              label=label, checkpoint=str(checkpoint), **extra)
    t0 = time.perf_counter()
    by_task: dict[str, list[Any]] = {}
    ctx = mp.get_context("spawn")  # fresh processes: no inherited OpenGL context or torch thread state
    with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=ctx, initializer=_worker_init,
                             initargs=(str(checkpoint), device, make_actor)) as pool, \
            tqdm(total=protocol.episodes_per_task * len(tasks), desc=f"eval {label}", unit="ep",
                 disable=not progress) as bar:
        futures = {pool.submit(_worker_task, (task, ti, protocol, env_cfg, out_dir is not None)): task
                   for ti, task in enumerate(tasks)}
        for fut in as_completed(futures):
            task = futures[fut]
            by_task[task] = fut.result()
            log_task_result(task, by_task[task])
            bar.update(len(by_task[task]))
    by_task = {task: by_task[task] for task in tasks}  # the given order, whatever finished first
    return summarize_episodes(by_task, protocol, env=block, out_dir=out_dir, label=label,
                              chart_title="Meta-World success rate (95% Wilson CI)", wall_s=time.perf_counter() - t0,
                              checkpoint=str(checkpoint), workers=workers, **extra)
