"""Closed-loop evaluation on the embedded Meta-World suite.

Rollouts run in waves of ``batch_envs`` simulators per task in lockstep, so one
``predict_action_chunk`` call serves the whole wave (batched inference). Each chunk is executed
open-loop for ``n_action_steps`` steps and the cameras render only at replanning steps.
Evaluation seeds start at :data:`pointact.envs.metaworld.EVAL_SEED_BASE` and never overlap the
training seeds of :mod:`pointact.envs.collect`.

Outputs in ``out_dir``: ``results.json`` (per-task successes, rate, 95% Wilson interval, seeds,
episode lengths), ``success.png`` (bar chart with CIs) and a few rollout GIFs in ``videos/``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointact.envs.metaworld import EVAL_SEED_BASE, MetaWorldEnv, MetaWorldEnvConfig, canonical_task_name
from pointact.eval.plots import save_success_chart, save_video
from pointact.eval.stats import SuccessStats

logger = logging.getLogger(__name__)

__all__ = [
    "ChunkFn",
    "EvalConfig",
    "evaluate_chunk_fn",
    "evaluate_metaworld",
    "evaluate_rollouts",
    "expert_chunk_fn",
    "format_results_table",
    "policy_chunk_fn",
]

#: ``fn(observations, envs) -> float32 (B, H, A)`` action chunks in robot units, one per env.
ChunkFn = Callable[[list[dict[str, Any]], list[MetaWorldEnv]], np.ndarray]

#: The env settings a checkpoint was trained with (written next to it by ``pointact demo``).
ENV_CONFIG_NAME = "metaworld_env.json"


@dataclass
class EvalConfig:
    """What :func:`evaluate_metaworld` runs.

    Attributes:
        tasks: Meta-World task names.
        episodes_per_task: rollouts per task (seeds ``seed + task_index * 10_000 + k``).
        seed: first evaluation seed, ``>= EVAL_SEED_BASE`` so no training layout is reused.
        n_action_steps: actions executed from each chunk before replanning (``None``: the policy's).
        batch_envs: simulators run in lockstep (one batched inference per replanning step).
        videos_per_task: rollouts per task saved as GIFs (the first episodes).
        env: simulator / camera settings (must match the training data's cameras and image size).
        out_dir: where results, chart and videos go (``None``: nothing is written).
    """

    tasks: tuple[str, ...]
    episodes_per_task: int = 20
    seed: int = EVAL_SEED_BASE
    n_action_steps: int | None = None
    batch_envs: int = 10
    videos_per_task: int = 1
    env: MetaWorldEnvConfig = field(default_factory=MetaWorldEnvConfig)
    out_dir: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            self.tasks = (self.tasks,)
        self.tasks = tuple(canonical_task_name(t) for t in self.tasks)
        if not self.tasks:
            raise ValueError("tasks must name at least one Meta-World task")
        if self.episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if self.seed < EVAL_SEED_BASE:
            raise ValueError(
                f"evaluation seed must be >= EVAL_SEED_BASE={EVAL_SEED_BASE} (training uses lower seeds), "
                f"got {self.seed}"
            )
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"n_action_steps must be >= 1 or None, got {self.n_action_steps}")
        if self.batch_envs < 1:
            raise ValueError(f"batch_envs must be >= 1, got {self.batch_envs}")
        if self.videos_per_task < 0:
            raise ValueError(f"videos_per_task must be >= 0, got {self.videos_per_task}")

    def task_seeds(self, task_index: int) -> list[int]:
        base = self.seed + task_index * 10_000
        return list(range(base, base + self.episodes_per_task))


# --------------------------------------------------------------------------- chunk functions
def policy_chunk_fn(model: Any) -> ChunkFn:
    """A loaded checkpoint (``pointact.data.CheckpointPolicy``) as a chunk function: the raw
    observations of a wave -> its processor (the training chain, augmentation off) -> one batched
    ``predict_action_chunk``."""

    def fn(observations: list[dict[str, Any]], envs: list[MetaWorldEnv]) -> np.ndarray:
        return model.predict(observations)

    return fn


def expert_chunk_fn(chunk_size: int = 1) -> ChunkFn:
    """Meta-World's scripted experts as a chunk function (a reference / harness check).

    With ``chunk_size > 1`` the expert's current action is repeated, i.e. executed open-loop.
    """
    from metaworld.policies import ENV_POLICY_MAP

    experts: dict[str, Any] = {}

    def fn(observations: list[dict[str, Any]], envs: list[MetaWorldEnv]) -> np.ndarray:
        out = np.zeros((len(envs), chunk_size, 4), np.float32)
        for i, env in enumerate(envs):
            expert = experts.setdefault(env.task, ENV_POLICY_MAP[f"{env.task}-v3"]())
            out[i] = np.clip(expert.get_action(env.expert_obs), -1, 1)
        return out

    return fn


# --------------------------------------------------------------------------- rollouts
def _rollout_wave(task: str, seeds: list[int], fn: ChunkFn, n_exec: int, env_cfg: MetaWorldEnvConfig,
                  record: int) -> list[dict[str, Any]]:
    """Run one episode per seed in lockstep; returns per-episode records (``frames`` if recorded)."""
    envs = [MetaWorldEnv(MetaWorldEnvConfig(**{**asdict(env_cfg), "task": task})) for _ in seeds]
    try:
        obs = [env.reset(seed=s)[0] for env, s in zip(envs, seeds)]
        records = [{"seed": s, "success": False, "steps": 0, "frames": [] if i < record else None}
                   for i, s in enumerate(seeds)]
        active = list(range(len(envs)))
        while active:
            chunk = np.asarray(fn([obs[i] for i in active], [envs[i] for i in active]), dtype=np.float32)
            if chunk.ndim != 3 or chunk.shape[0] != len(active) or chunk.shape[2] != 4:
                raise ValueError(f"chunk function must return (B={len(active)}, H, 4) actions, got {chunk.shape}")
            steps = min(n_exec, chunk.shape[1])
            still = []
            for row, i in enumerate(active):
                env, rec = envs[i], records[i]
                done = False
                for k in range(steps):
                    render = k == steps - 1
                    o, _, terminated, truncated, info = env.step(chunk[row, k], render=render)
                    rec["steps"] += 1
                    if rec["frames"] is not None:
                        rec["frames"].append(o["images"][env_cfg.cameras[0]] if render else env.render_rgb())
                    if info["success"]:
                        rec["success"] = True
                    if terminated or truncated:
                        done = True
                        break
                    obs[i] = o
                if not done:
                    still.append(i)
            active = still
        return records
    finally:
        for env in envs:
            env.close()


def evaluate_chunk_fn(fn: ChunkFn, cfg: EvalConfig, n_action_steps: int, progress: bool = True,
                      label: str = "policy") -> dict[str, Any]:
    """Evaluate a chunk function on ``cfg.tasks``; returns the results dict (also written to disk)."""
    n_exec = cfg.n_action_steps or n_action_steps

    def rollout(task: str, seeds: list[int], record: int) -> list[dict[str, Any]]:
        return _rollout_wave(task, seeds, fn, n_exec, cfg.env, record)

    return evaluate_rollouts(rollout, cfg, progress=progress, label=label, extra={"n_action_steps": n_exec})


#: ``rollout(task, seeds, record) -> records`` (``seed``, ``success``, ``steps``, ``frames`` or None).
RolloutFn = Callable[[str, list[int], int], list[dict[str, Any]]]


def evaluate_rollouts(rollout: RolloutFn, cfg: EvalConfig, progress: bool = True, label: str = "policy",
                      task_extra: Callable[[list[dict[str, Any]]], dict[str, Any]] | None = None,
                      extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The evaluation loop shared by chunk functions and rollout actors: waves of ``cfg.batch_envs``
    seeds per task through ``rollout``, success stats with 95% Wilson intervals, GIFs of the first
    ``cfg.videos_per_task`` episodes, ``results.json`` and ``success.png`` in ``cfg.out_dir``.

    ``task_extra(records)`` adds per-task fields, ``extra`` top-level ones.
    """
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    out_dir = Path(cfg.out_dir) if cfg.out_dir else None
    tasks_out: dict[str, Any] = {}
    bar = tqdm(total=cfg.episodes_per_task * len(cfg.tasks), desc=f"eval {label}", unit="ep",
               disable=not progress)
    try:
        for ti, task in enumerate(cfg.tasks):
            seeds = cfg.task_seeds(ti)
            records: list[dict[str, Any]] = []
            for start in range(0, len(seeds), cfg.batch_envs):
                wave = seeds[start : start + cfg.batch_envs]
                record = max(0, cfg.videos_per_task - start) if out_dir is not None else 0
                records += rollout(task, wave, record)
                bar.update(len(wave))
                bar.set_postfix(task=task, success=f"{np.mean([r['success'] for r in records]):.2f}")
            stats = SuccessStats.from_outcomes([r["success"] for r in records])
            videos = []
            if out_dir is not None:
                for r in records:
                    if r["frames"]:
                        tag = "success" if r["success"] else "fail"
                        path = save_video(r["frames"][::2], out_dir / "videos" / f"{task}_seed{r['seed']}_{tag}.gif",
                                          fps=20)
                        videos.append(str(path))
            tasks_out[task] = {
                **stats.to_dict(),
                "seeds": [r["seed"] for r in records],
                "success_per_episode": [bool(r["success"]) for r in records],
                "steps_per_episode": [int(r["steps"]) for r in records],
                **(task_extra(records) if task_extra is not None else {}),
                "videos": videos,
            }
            logger.info("%s: %d/%d success (%.0f%%, 95%% CI %.0f-%.0f%%)", task, stats.successes, stats.trials,
                        100 * stats.rate, 100 * stats.ci_low, 100 * stats.ci_high)
    finally:
        bar.close()
    all_outcomes = [s for t in tasks_out.values() for s in t["success_per_episode"]]
    overall = SuccessStats.from_outcomes(all_outcomes)
    results = {
        "label": label,
        "tasks": tasks_out,
        "mean_success": float(np.mean([t["rate"] for t in tasks_out.values()])),
        "overall": overall.to_dict(),
        "episodes_per_task": cfg.episodes_per_task,
        **(extra or {}),
        "max_episode_steps": cfg.env.max_episode_steps,
        "first_seed": cfg.seed,
        "env": asdict(cfg.env),
        "wall_s": time.perf_counter() - t0,
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "results.json").write_text(json.dumps(results, indent=2))
        chart = {label: {t: v for t, v in tasks_out.items()}}
        chart[label]["mean"] = {"rate": results["mean_success"], "ci_low": overall.ci_low,
                                "ci_high": overall.ci_high, "trials": overall.trials}
        results["chart"] = str(save_success_chart(chart, out_dir / "success.png"))
        (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    return results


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
    d = {k: v for k, v in d.items() if k in MetaWorldEnvConfig.__dataclass_fields__ and k != "task"}
    if "cameras" in d:
        d["cameras"] = tuple(d["cameras"])
    return MetaWorldEnvConfig(**d)


def evaluate_metaworld(checkpoint: str | Path, tasks: Sequence[str], episodes_per_task: int = 20, *,
                       out_dir: str | Path | None = None, device: str = "cpu", progress: bool = True,
                       **overrides: Any) -> dict[str, Any]:
    """Load a checkpoint (policy + processor, ``pointact.data.load_checkpoint_policy``) and evaluate it on Meta-World.

    ``overrides`` are :class:`EvalConfig` fields (``seed``, ``n_action_steps``, ``batch_envs``,
    ``videos_per_task``, ``env``). The env defaults to the checkpoint's ``metaworld_env.json`` and
    must render the processor's cameras at the recorded size.
    """
    from pointact.data.processor import load_checkpoint_policy

    path = Path(checkpoint)
    model = load_checkpoint_policy(path, device=device)
    env_cfg = overrides.pop("env", None) or load_env_config(path)
    if "max_episode_steps" in overrides:
        env_cfg = MetaWorldEnvConfig(**{**asdict(env_cfg), "max_episode_steps": overrides.pop("max_episode_steps")})
    model.processor.check_render(env_cfg.cameras, env_cfg.image_size, "the evaluation env (metaworld_env.json)")
    cfg = EvalConfig(tasks=tuple(tasks), episodes_per_task=episodes_per_task, env=env_cfg,
                     out_dir=str(out_dir) if out_dir is not None else None, **overrides)
    results = evaluate_chunk_fn(policy_chunk_fn(model), cfg, model.processor.n_action_steps, progress=progress,
                                label=model.processor.policy_type)
    results["checkpoint"] = str(path)
    if cfg.out_dir:
        (Path(cfg.out_dir) / "results.json").write_text(json.dumps(results, indent=2))
    return results


def format_results_table(results: dict[str, Any]) -> str:
    """A plain-text table: task, successes/trials, rate and 95% CI, plus the mean."""
    lines = [f"{'task':<24} {'success':>9} {'rate':>6}   95% CI", "-" * 52]
    for task, r in results["tasks"].items():
        lines.append(f"{task:<24} {r['successes']:>4}/{r['trials']:<4} {100 * r['rate']:>5.0f}%  "
                     f"[{100 * r['ci_low']:.0f}, {100 * r['ci_high']:.0f}]")
    o = results["overall"]
    lines.append("-" * 52)
    lines.append(f"{'mean':<24} {o['successes']:>4}/{o['trials']:<4} {100 * results['mean_success']:>5.0f}%  "
                 f"[{100 * o['ci_low']:.0f}, {100 * o['ci_high']:.0f}]")
    return "\n".join(lines)
