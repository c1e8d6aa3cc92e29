"""The RLBench runner of :func:`pointact.eval.evaluate`: keyframe policies through the motion planner, fixed seeds.

Needs RLBench, PyRep and CoppeliaSim, which the user installs (``pip install`` of RLBench /
PyRep from their repositories, ``COPPELIASIM_ROOT`` set, a display or ``xvfb-run``); importing
this module without them works, running :func:`run_rlbench` raises an ``ImportError`` that
says what to install (:func:`pointact.envs.rlbench.env.require_rlbench`). The protocol's fields map
onto :class:`RLBenchEvalConfig`: ``episodes_per_task``, ``first_seed`` = ``seed``, ``max_steps`` =
``max_keyframes``.

Protocol (HybridVLA / PerAct style): for each task, ``episodes_per_task`` (100) episodes, episode
``k`` seeded with ``seed + k`` (numpy and ``random``) before ``task.reset()``, so the variation and
object layout are reproducible, or with ``seeds[k]`` of an explicit list. The evaluation split is
held out from training by construction: its seeds start at :data:`RLBENCH_EVAL_SEED_BASE`, and
before anything runs :func:`check_eval_split` refuses seeds that a training demonstration of the
checkpoint's store (``data.root`` of its ``train_config.json``, or ``train_store``) was recorded
with, whether as the store's episode seed or as the numpy random state RLBench saves with every
demo (``Demo.random_seed``, the state ``task.reset()`` starts from). At each step the policy predicts the next keyframe
``[x, y, z, euler xyz, open]`` (world frame) from the front camera, executed as an end-effector
pose through the planner (``EndEffectorPoseViaPlanning``) and a discrete gripper, for at most
``max_keyframes`` (25) steps; a planning failure ends the episode as a failure. Each task runs
behind the :class:`pointact.envs.base.Env` protocol (:class:`RLBenchTaskEnv`) in the shared
rollout loop (:mod:`pointact.eval.rollout`), driven by the keyframe actor of every simulator
(:class:`PlannerKeyframeActor` on the keypoint-executor interface: a pose outside the scene
bounds is refused before the planner sees it). Results per episode go to
``<out_dir>/episodes.jsonl`` (resumable, like LIBERO), the summary to ``results.json``
(:mod:`pointact.eval.results`).
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pointact.envs.base import EnvSpec, EvalProtocol
from pointact.envs.rlbench.env import (
    RLBENCH_EVAL_SEED_BASE,
    RLBenchTaskEnv,
    launch_rlbench,
    require_rlbench,
    rlbench_observation_to_raw,
)
from pointact.envs.rlbench.importer import HYBRIDVLA_TASKS
from pointact.eval.keyframe import KeyframeActor, KeyposeFn, policy_keypose_fn
from pointact.eval.results import EpisodeLog, build_results, write_results
from pointact.eval.rollout import rollout
from pointact.eval.shard import Shard, shard_block

logger = logging.getLogger(__name__)

__all__ = ["RLBENCH_EVAL_SEED_BASE", "PlannerKeyframeActor", "RLBenchEvalConfig", "RLBenchTaskEnv",
           "check_eval_split", "rlbench_observation_to_raw", "run_rlbench"]

EPISODES_FILE = "episodes.jsonl"



@dataclass
class RLBenchEvalConfig:
    """What :func:`run_rlbench` runs.

    Attributes:
        tasks: RLBench task names (default: the 10 HybridVLA tasks).
        episodes_per_task: episodes per task (the protocol: 100).
        seed: episode ``k`` of every task is seeded with ``seed + k`` (default: the held-out range
            from :data:`RLBENCH_EVAL_SEED_BASE`).
        seeds: an explicit list of episode seeds instead (``episodes_per_task`` becomes its length).
        train_store: the training demonstrations' episode store, checked to share no seed with the
            evaluation (:func:`check_eval_split`); ``None`` = the checkpoint's ``data.root``.
        max_keyframes: policy steps (keyframes) per episode.
        cameras / image_size: rendered views (the training data: front, 256 x 256).
        headless: run CoppeliaSim without a window.
        out_dir: results and the per-episode JSONL.
    """

    tasks: tuple[str, ...] = HYBRIDVLA_TASKS
    episodes_per_task: int = 100
    seed: int = RLBENCH_EVAL_SEED_BASE
    seeds: tuple[int, ...] | None = None
    train_store: str | None = None
    max_keyframes: int = 25
    cameras: tuple[str, ...] = ("front",)
    image_size: int = 256
    headless: bool = True
    out_dir: str = "runs/eval_rlbench"

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            self.tasks = (self.tasks,)
        self.tasks = tuple(self.tasks)
        if not self.tasks:
            raise ValueError("tasks must name at least one RLBench task, e.g. close_box")
        if self.seeds is not None:
            self.seeds = tuple(int(s) for s in self.seeds)
            if not self.seeds or len(set(self.seeds)) != len(self.seeds) or min(self.seeds) < 0:
                raise ValueError(f"seeds must be a non-empty list of distinct seeds >= 0, got {self.seeds}")
            self.episodes_per_task = len(self.seeds)
        if self.episodes_per_task < 1 or self.max_keyframes < 1:
            raise ValueError(f"episodes_per_task and max_keyframes must be >= 1, got "
                             f"{self.episodes_per_task} and {self.max_keyframes}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")

    def episode_seeds(self) -> list[int]:
        """The seed of episode ``k`` of every task, ``k = 0 .. episodes_per_task - 1``."""
        if self.seeds is not None:
            return list(self.seeds)
        return [self.seed + k for k in range(self.episodes_per_task)]


_MT_KEY = re.compile(r"array\(\[([\d,\s]+)\]\s*,\s*dtype=uint32\)\s*,\s*(\d+)")


def _state_fingerprint(state: Any) -> tuple[int, ...] | None:
    """``(pos, *key)`` of a numpy MT19937 random state: a ``np.random.get_state()`` tuple or the
    ``repr`` of one (the RLBench importer keeps ``repr(demo.random_seed)`` in each episode's info);
    None when it is neither."""
    if isinstance(state, tuple) and len(state) >= 3 and state[0] == "MT19937":
        return (int(state[2]), *np.asarray(state[1], np.int64).tolist())
    if isinstance(state, str):
        m = _MT_KEY.search(state)
        if m:
            return (int(m.group(2)), *(int(v) for v in m.group(1).replace(",", " ").split()))
    return None


def check_eval_split(eval_seeds: Iterable[int], train_store: str | Path) -> None:
    """Raise ``ValueError`` when an evaluation seed reproduces a training demonstration of ``train_store``.

    A seed ``s`` overlaps when the store records it as an episode seed (``EpisodeWriter(seed=...)``),
    or when ``np.random.seed(s)`` gives the random state an imported RLBench demo started from
    (``random_seed`` in the episode info): the evaluation episode would then replay that demo's
    variation and object layout.
    """
    import json

    from pointact.data.store import EpisodeStore

    store = EpisodeStore(train_store)
    seeds = [int(s) for s in eval_seeds]
    by_seed = {int(s): e for e, s in enumerate(store.seeds) if int(s) >= 0}
    by_state: dict[tuple[int, ...], int] = {}
    for e, raw in enumerate(store.infos):
        fp = _state_fingerprint(json.loads(raw or "{}").get("random_seed"))
        if fp is not None:
            by_state[fp] = e
    clashes = []
    for s in seeds:
        if s in by_seed:
            clashes.append(f"seed {s} = the seed of training episode {by_seed[s]}")
        e = by_state.get(_state_fingerprint(np.random.RandomState(s).get_state()))
        if e is not None:
            clashes.append(f"seed {s} = the random state training demo {e} was recorded from")
    if clashes:
        raise ValueError(
            f"the RLBench evaluation split overlaps the training demonstrations of {train_store}: "
            + "; ".join(clashes[:5]) + (f" (+{len(clashes) - 5} more)" if len(clashes) > 5 else "")
            + f"; evaluate on held-out seeds (the default range starts at {RLBENCH_EVAL_SEED_BASE}: drop --seed, "
            "or pass seeds no training demo used)"
        )


def _training_store(checkpoint: str | Path, train_store: str | None) -> Path | None:
    """``train_store``, else the checkpoint's own training store (:func:`pointact.train.config.training_store`)."""
    from pointact.train.config import training_store

    if train_store is not None:
        if not Path(train_store).is_dir():
            raise ValueError(f"train_store {train_store} is not a directory; pass the training episode store")
        return Path(train_store)
    return training_store(checkpoint)


class PlannerKeyframeActor(KeyframeActor):
    """Keyframe control through RLBench's planner (:class:`pointact.envs.rlbench.executor.RLBenchPlannerExecutor`,
    the env's own executor: one planner step per keypose); episode records also carry the env's
    planner error."""

    def __init__(self, predict: KeyposeFn, envs: list[RLBenchTaskEnv], max_keyframes: int) -> None:
        super().__init__(predict, max_keyframes=max_keyframes)
        self.envs = envs

    def episode_info(self, env_index: int) -> dict[str, Any]:
        return {**super().episode_info(env_index), "error": self.envs[env_index].error}


def run_rlbench(policy: str | Path, spec: EnvSpec, tasks: Sequence[str] | None, protocol: EvalProtocol, *,
                out_dir: str | Path | None = None, device: str = "cpu", progress: bool = True, workers: int = 1,
                shard: Shard | None = None, **overrides: Any) -> dict[str, Any]:
    """Evaluate a keyframe checkpoint directory on RLBench (see the module docstring); returns the summary.

    Episode ``k`` is seeded with ``protocol.first_seed + k`` (the held-out range from
    :data:`RLBENCH_EVAL_SEED_BASE` by default). ``overrides``: other :class:`RLBenchEvalConfig` fields
    (``seeds``, ``train_store``, ``cameras``, ``image_size``, ``headless``); results go to ``out_dir``
    (default ``runs/eval_rlbench``). The split is checked (:func:`check_eval_split`) before
    CoppeliaSim starts. ``shard``: only its part of the (task, episode) list, every ``N``-th
    (:mod:`pointact.eval.shard`).
    """
    if not isinstance(policy, (str, Path)):
        raise ValueError("RLBench evaluates a checkpoint directory (its keyposes go to the planner), got "
                         f"{type(policy).__name__}")
    if workers != 1:
        raise ValueError("RLBench runs in one process (one CoppeliaSim launch); workers are implemented for "
                         "metaworld and libero")
    checkpoint = policy
    cfg = RLBenchEvalConfig(tasks=tuple(tasks or spec.tasks), episodes_per_task=protocol.episodes_per_task,
                            seed=protocol.first_seed, max_keyframes=protocol.max_steps or RLBenchEvalConfig.max_keyframes,
                            out_dir=str(out_dir or RLBenchEvalConfig.out_dir), **overrides)
    store = _training_store(checkpoint, cfg.train_store)
    if store is not None:
        check_eval_split(cfg.episode_seeds(), store)
    else:
        logger.warning("no training store found for %s (no data.root in its train_config.json): the evaluation "
                       "seeds are not checked against the training demos; pass train_store=...", checkpoint)
    seeds = cfg.episode_seeds()
    work = [(name, k) for name in cfg.tasks for k in range(cfg.episodes_per_task)]
    extra: dict[str, Any] = {}
    if shard is not None:
        extra["shard"] = shard_block(shard, [[(name, seeds[k])] for name, k in work], checkpoint)
        work = shard.select(work)
    api = require_rlbench()
    from tqdm import tqdm

    from pointact.data.inference import InferencePolicy

    model = InferencePolicy.from_checkpoint(checkpoint, device=device)
    model.processor.check_render(cfg.cameras, cfg.image_size, "the evaluation env")
    out = Path(cfg.out_dir)
    log = EpisodeLog(out / EPISODES_FILE)
    # resume: episodes already run with the seeds of this split (another split's records are not reused)
    records = [r for r in log.load() if "seed" in r and 0 <= r.get("episode", -1) < len(seeds)
               and r["seed"] == seeds[r["episode"]]]
    done = {(r["task"], r["episode"]) for r in records}
    env = launch_rlbench(api, cfg.cameras, cfg.image_size, cfg.headless)
    try:
        for name in cfg.tasks:
            todo = [k for task, k in work if task == name and (name, k) not in done]
            if not todo:
                continue
            task_env = RLBenchTaskEnv(env.get_task(api["task_file_to_task_class"](name)), cfg.cameras)
            actor = PlannerKeyframeActor(policy_keypose_fn(model), [task_env], cfg.max_keyframes)
            for k in tqdm(todo, desc=f"rlbench {name}", unit="ep", disable=not progress):
                start = time.perf_counter()
                (rec,) = rollout([task_env], [seeds[k]], actor, task=name, max_steps=cfg.max_keyframes)
                record = {**rec.to_dict(), "episode": k, "checkpoint": str(checkpoint),
                          "wall_s": round(time.perf_counter() - start, 3)}
                log.append(record)
                records.append(record)
    finally:
        env.shutdown()
    wanted = set(work)
    kept = sorted((r for r in records if (r["task"], r["episode"]) in wanted),
                  key=lambda r: (cfg.tasks.index(r["task"]), r["episode"]))
    protocol = EvalProtocol(episodes_per_task=cfg.episodes_per_task, max_steps=cfg.max_keyframes, parallel_envs=1,
                            first_seed=seeds[0], n_action_steps=1, videos_per_task=0)
    results = build_results(kept, label="policy", protocol={**protocol.to_dict(), "max_keyframes": cfg.max_keyframes,
                                                    "seeds": seeds},
                            env={"benchmark": "rlbench", "cameras": list(cfg.cameras), "image_size": cfg.image_size},
                            checkpoint=str(checkpoint), **extra)
    return write_results(results, out, chart=False)

