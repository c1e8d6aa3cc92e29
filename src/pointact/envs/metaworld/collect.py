"""Scripted-expert demonstrations for Meta-World, recorded in parallel processes.

:func:`record_expert_episode` runs Meta-World's scripted policy (``metaworld.policies``) for one
``(task, seed)`` and returns the raw observations and actions (:class:`ExpertEpisode`), or
``None`` when the expert fails. :func:`collect_metaworld` fans ``(task, seed)`` jobs out to
worker processes, keeps the first ``episodes_per_task`` successful episodes of every task (in
seed order, so a collection is reproducible), and writes them into an episode store through
:func:`write_episodes` (``pointact.data.store.EpisodeWriter``).

Seeds: task ``i`` of the list draws episode seeds ``seed + i * SEED_STRIDE_PER_TASK + k``,
``k = 0, 1, ...``; all stay below :data:`pointact.envs.metaworld.EVAL_SEED_BASE`, so
evaluation episodes never reuse a training layout.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointact.config_io import to_dict
from pointact.data.keyframes import keyframe_flags
from pointact.envs.keyframes import KEYFRAME_FLAG_KEY, KEYFRAME_POSE_KEY
from pointact.envs.metaworld.env import (
    EVAL_SEED_BASE,
    METAWORLD_FPS,
    MetaWorldEnv,
    MetaWorldEnvConfig,
    canonical_task_name,
)
from pointact.envs.metaworld.keyframes import (
    KEYFRAME_RULES,
    metaworld_keyframe_poses,
    metaworld_rule_keyframes,
)
from pointact.envs.pool import SEED_STRIDE_PER_TASK, WorkerPool, check_collection_counts, first_successes

logger = logging.getLogger(__name__)


@dataclass
class ExpertEpisode:
    """One successful (or failed) expert rollout, stacked over its ``T`` steps.

    ``obs_t`` is the observation *before* ``action_t``; the final observation after the last
    action is not kept. Static camera parameters are stored once per camera.

    Attributes:
        images: ``{cam: uint8 (T, H, W, 3)}`` RGB, row 0 = top.
        depths: ``{cam: float32 (T, H, W)}`` metres along the camera z axis, 0 = invalid.
        K_cam: ``{cam: float32 (3, 3)}``; T_world_cam: ``{cam: float32 (4, 4)}`` (static cameras).
        state: float32 (T, 4) hand xyz (m, world) + gripper opening.
        action: float32 (T, 4) the expert's actions, clipped to [-1, 1].
        objects: float32 (T, 6) the two object positions of Meta-World's privileged observation
            (m, world; :func:`pointact.envs.metaworld.keyframes.metaworld_object_positions`), for
            the keyframe rule's contact onsets; not stored with the episodes.
        instruction / task / seed / success: episode metadata.
    """

    task: str
    seed: int
    instruction: str
    success: bool
    state: np.ndarray
    action: np.ndarray
    objects: np.ndarray | None = None
    images: dict[str, np.ndarray] = field(default_factory=dict)
    depths: dict[str, np.ndarray] = field(default_factory=dict)
    K_cam: dict[str, np.ndarray] = field(default_factory=dict)
    T_world_cam: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.action.shape[0])

    def observation(self, t: int) -> dict[str, Any]:
        """The raw observation dict (``docs/architecture.md``) of step ``t``."""
        return {
            "images": {c: v[t] for c, v in self.images.items()},
            "depths": {c: v[t] for c, v in self.depths.items()},
            "K_cam": dict(self.K_cam),
            "T_world_cam": dict(self.T_world_cam),
            "state": self.state[t],
            "instruction": self.instruction,
        }


@dataclass
class CollectConfig:
    """What :func:`collect_metaworld` records.

    Attributes:
        tasks: Meta-World task names (any of the 50).
        episodes_per_task: successful episodes kept per task.
        seed: first episode seed; must keep all seeds below the evaluation range.
        workers: worker processes (each owns its simulators and renderer).
        env: camera / image settings of the recorded observations.
        max_attempts_factor: give up on a task after ``factor * episodes_per_task + 5`` seeds.
        post_success_steps: expert steps recorded after the first success
            (:func:`record_expert_episode`).
    """

    tasks: tuple[str, ...]
    episodes_per_task: int
    seed: int = 0
    workers: int = 2
    env: MetaWorldEnvConfig = field(default_factory=MetaWorldEnvConfig)
    max_attempts_factor: float = 3.0
    post_success_steps: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            self.tasks = (self.tasks,)
        self.tasks = tuple(canonical_task_name(t) for t in self.tasks)
        if not self.tasks:
            raise ValueError("tasks must name at least one Meta-World task, e.g. ('pick-place',)")
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks contains duplicates: {self.tasks}")
        check_collection_counts("episodes_per_task", self.episodes_per_task, self.workers, self.max_attempts_factor)
        if self.post_success_steps < 0:
            raise ValueError(f"post_success_steps must be >= 0, got {self.post_success_steps}")
        last = self.seed + len(self.tasks) * SEED_STRIDE_PER_TASK
        if self.seed < 0 or last >= EVAL_SEED_BASE:
            raise ValueError(
                f"training seeds [{self.seed}, {last}) must lie in [0, {EVAL_SEED_BASE}) so they never "
                "overlap evaluation seeds; choose a smaller seed"
            )
        if self.max_attempts(self.episodes_per_task) > SEED_STRIDE_PER_TASK:
            raise ValueError(f"episodes_per_task {self.episodes_per_task} is too large (max ~3000)")

    def max_attempts(self, n: int) -> int:
        return int(self.max_attempts_factor * n) + 5

    def task_seeds(self, task_index: int) -> Iterator[int]:
        base = self.seed + task_index * SEED_STRIDE_PER_TASK
        return iter(range(base, base + self.max_attempts(self.episodes_per_task)))


def record_expert_episode(env: MetaWorldEnv, seed: int, post_success_steps: int = 0,
                          on_frame: Callable[[MetaWorldEnv, dict[str, Any]], None] | None = None,
                          render: bool = True) -> ExpertEpisode:
    """Run the scripted expert of ``env.task`` from ``reset(seed)`` until success or time-out.

    ``post_success_steps``: keep recording this many expert steps after the first success (the
    expert goes on toward its goal), so an episode's last frame lies inside the success region
    rather than on its boundary, which a keyframe policy's last pose is learned from.
    ``on_frame(env, obs)`` is called on every recorded frame while the simulator is in that frame's
    state (diagnostics render more of it there, e.g. :meth:`MetaWorldEnv.object_labels`).
    ``render=False``: states, actions and object positions only (no images: what the keyframe
    rule needs).
    """
    from metaworld.policies import ENV_POLICY_MAP

    from pointact.envs.metaworld.keyframes import metaworld_object_positions

    expert = ENV_POLICY_MAP[f"{env.task}-v3"]()
    obs, info = env.reset(seed=seed, render=render)
    frames: list[dict[str, Any]] = []
    actions: list[np.ndarray] = []
    privileged: list[np.ndarray] = []
    success = False
    extra = 0
    while True:
        action = np.clip(expert.get_action(env.expert_obs), -1.0, 1.0).astype(np.float32)
        if on_frame is not None:
            on_frame(env, obs)
        frames.append(obs)
        actions.append(action)
        privileged.append(np.array(env.expert_obs, np.float32))
        if success:
            extra += 1
        obs, _, terminated, truncated, step_info = env.step(action, render=render)
        if step_info["success"]:
            success = True
        if truncated or (success and extra >= post_success_steps) or (terminated and not success):
            break
    cams = env.cfg.cameras if render else ()
    return ExpertEpisode(
        task=env.task,
        seed=int(seed),
        instruction=info["instruction"],
        success=success,
        state=np.stack([f["state"] for f in frames]).astype(np.float32),
        action=np.stack(actions),
        objects=metaworld_object_positions(np.stack(privileged)),
        images={c: np.stack([f["images"][c] for f in frames]) for c in cams},
        depths={c: np.stack([f["depths"][c] for f in frames]) for c in cams} if render and env.cfg.render_depth else {},
        K_cam={c: frames[0]["K_cam"][c] for c in cams},
        T_world_cam={c: frames[0]["T_world_cam"][c] for c in cams},
    )


# --------------------------------------------------------------------------- worker processes
@dataclass
class ExpertWorker:
    """Records expert episodes of ``(task, seed)`` jobs (a :class:`pointact.envs.pool.WorkerPool`
    worker): one torch thread, one simulator per task kept open between jobs."""

    env_cfg: dict[str, Any]
    post_success_steps: int = 0
    envs: dict[str, MetaWorldEnv] = field(default_factory=dict, repr=False)

    def setup(self) -> None:
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:  # pragma: no cover - torch is a core dependency
            pass

    def __call__(self, job: tuple[str, int]) -> ExpertEpisode:
        task, seed = job
        env = self.envs.get(task)
        if env is None:
            env = self.envs[task] = MetaWorldEnv(MetaWorldEnvConfig(**{**self.env_cfg, "task": task}))
        return record_expert_episode(env, seed, self.post_success_steps)

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


def iter_expert_episodes(cfg: CollectConfig, progress: bool = True,
                         attempts: dict[str, dict[str, int]] | None = None) -> Iterator[ExpertEpisode]:
    """Yield the first ``cfg.episodes_per_task`` successful episodes of every task.

    Episodes of one task come in seed order; failed expert rollouts are dropped (and logged).
    Jobs run in ``cfg.workers`` spawned processes (``workers == 1``: in this process).
    ``attempts``, when given, is filled with ``{task: {"tried": seeds rolled out, "failed": dropped}}``.
    """
    from tqdm.auto import tqdm


    env_cfg = {k: v for k, v in to_dict(cfg.env).items() if k != "task"}
    n = cfg.episodes_per_task
    bar = tqdm(total=n * len(cfg.tasks), desc="collect metaworld", unit="ep", disable=not progress)
    try:
        with WorkerPool(ExpertWorker(env_cfg, cfg.post_success_steps), cfg.workers) as pool:
            for ti, task in enumerate(cfg.tasks):
                yield from first_successes(task, cfg.task_seeds(ti), n, pool, bar, attempts)
    finally:
        bar.close()


# --------------------------------------------------------------------------- the store
def write_episodes(episodes: Iterable[ExpertEpisode], out: str | Path, *, env_cfg: MetaWorldEnvConfig,
                   extra: dict[str, Any] | None = None,
                   keyframe_rules: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Append episodes to the episode store at ``out`` (created if missing); returns a summary.

    Every episode records its ``task``, ``seed``, ``instruction``, ``success`` and (in ``info``) its
    keyframes; frames hold the raw observation (images, depths in millimetres on disk, K_cam,
    T_world_cam, state), the expert's ``action`` and the keyframe extras of
    :mod:`pointact.envs.metaworld.keyframes`: ``extra/keyframe`` (bool (1,)) and ``extra/keyframe_pose``
    (float32 (7,) ``[hand xyz, 0, 0, 0, open]``, the classification head's target).
    ``keyframe_rules``: ``{task: rule}`` (:data:`pointact.envs.metaworld.keyframes.KEYFRAME_RULES`) for
    the flags; tasks not named get the ``"motion"`` rule. The rule is recorded in ``info``.
    """
    rules = dict(keyframe_rules or {})
    unknown = {t: r for t, r in rules.items() if r not in KEYFRAME_RULES}
    if unknown:
        raise ValueError(f"unknown keyframe rule(s) {unknown}; choose from {tuple(KEYFRAME_RULES)}")
    from pointact.data.store import EpisodeWriter, StoreMetadata

    size = env_cfg.image_size
    metadata = StoreMetadata(
        fps=METAWORLD_FPS,
        env="metaworld",
        cameras=list(env_cfg.cameras),
        image_hw={c: [size, size] for c in env_cfg.cameras},
        has_depth=list(env_cfg.cameras) if env_cfg.render_depth else [],
        depth_unit="mm",
        state_dim=MetaWorldEnv.state_dim,
        action_dim=MetaWorldEnv.action_dim,
        state_space="hand xyz (m, world) + gripper opening [0, 1]",
        action_space="hand xyz delta (1 = 1 cm, clipped to [-1, 1]) + gripper effort [-1 open, 1 close]",
        extra=extra or {},
    )
    per_task: dict[str, int] = {}
    seeds: dict[str, list[int]] = {}
    steps = 0
    with EpisodeWriter(out, metadata) as writer:
        for ep in episodes:
            frames = [ep.observation(t) for t in range(ep.length)]
            rule = rules.get(ep.task, "motion")
            keyframes = metaworld_rule_keyframes(ep.state, ep.action, ep.objects, rule)
            flags = keyframe_flags(ep.length, keyframes)
            poses = metaworld_keyframe_poses(ep.state, ep.action)
            extras = [{KEYFRAME_FLAG_KEY: flags[t : t + 1], KEYFRAME_POSE_KEY: poses[t]} for t in range(ep.length)]
            writer.add_episode(frames, ep.action, ep.instruction, success=ep.success, task=ep.task, seed=ep.seed,
                               extras=extras, info={"env": "metaworld", "keyframes": keyframes, "keyframe_rule": rule})
            per_task[ep.task] = per_task.get(ep.task, 0) + 1
            seeds.setdefault(ep.task, []).append(ep.seed)
            steps += ep.length
    return {"out": str(out), "episodes": sum(per_task.values()), "steps": steps,
            "episodes_per_task": per_task, "seeds": seeds}


def collect_metaworld(
    tasks: Sequence[str],
    episodes_per_task: int,
    out: str | Path,
    workers: int = 2,
    seed: int = 0,
    *,
    env: MetaWorldEnvConfig | None = None,
    progress: bool = True,
    post_success_steps: int = 0,
    keyframe_rules: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Record ``episodes_per_task`` successful expert episodes of every task into the store ``out``.

    ``keyframe_rules``: ``{task: "motion" | "pause"}``, the rule of the stored keyframe flags
    (:func:`write_episodes`; default ``"motion"``).

    Returns the summary of :func:`write_episodes` plus ``wall_s`` and ``expert_attempts``
    (``{task: {"tried": n, "failed": n}}``: the scripted expert's rollouts, failed ones dropped).
    """
    cfg = CollectConfig(tasks=tuple(tasks), episodes_per_task=episodes_per_task, seed=seed, workers=workers,
                        env=env or MetaWorldEnvConfig(), post_success_steps=post_success_steps)
    t0 = time.perf_counter()
    extra = {"source": "metaworld-scripted-experts", "collect": {
        "tasks": list(cfg.tasks), "episodes_per_task": cfg.episodes_per_task, "seed": cfg.seed,
        "post_success_steps": cfg.post_success_steps,
        "keyframe_rules": {t: (keyframe_rules or {}).get(t, "motion") for t in cfg.tasks},
        "env": {k: v for k, v in to_dict(cfg.env).items() if k != "task"}}}
    attempts: dict[str, dict[str, int]] = {}
    summary = write_episodes(iter_expert_episodes(cfg, progress=progress, attempts=attempts), out, env_cfg=cfg.env,
                             extra=extra, keyframe_rules=keyframe_rules)
    summary["wall_s"] = time.perf_counter() - t0
    summary["expert_attempts"] = attempts
    tried, failed = sum(a["tried"] for a in attempts.values()), sum(a["failed"] for a in attempts.values())
    logger.info("collected %d episodes (%d steps) of %d tasks into %s in %.0f s; the scripted expert failed %d of "
                "%d attempts (dropped)", summary["episodes"], summary["steps"], len(cfg.tasks), out, summary["wall_s"],
                failed, tried)
    return summary
