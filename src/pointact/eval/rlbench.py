"""RLBench evaluation client: keyframe policies through the motion planner, fixed seeds.

Needs RLBench, PyRep and CoppeliaSim, which the user installs (``pip install`` of RLBench /
PyRep from their repositories, ``COPPELIASIM_ROOT`` set, a display or ``xvfb-run``); importing
this module without them works, calling :func:`evaluate_rlbench` raises an ``ImportError`` that
says what to install.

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

from pointact.envs.rlbench.env import RLBenchTaskEnv, rlbench_observation_to_raw
from pointact.envs.rlbench.importer import HYBRIDVLA_TASKS
from pointact.eval.keyframe import KeyframeActor, KeyposeFn, policy_keypose_fn
from pointact.eval.results import EpisodeLog, build_results, write_results
from pointact.eval.rollout import EvalProtocol, rollout

logger = logging.getLogger(__name__)

__all__ = ["RLBENCH_EVAL_SEED_BASE", "PlannerKeyframeActor", "RLBenchEvalConfig", "RLBenchTaskEnv",
           "check_eval_split", "evaluate_rlbench", "require_rlbench", "rlbench_observation_to_raw"]

EPISODES_FILE = "episodes.jsonl"

#: First seed of the held-out evaluation split; training demonstrations recorded with integer seeds
#: stay below it (RLBench's own demos carry a random state, checked by :func:`check_eval_split`).
RLBENCH_EVAL_SEED_BASE = 1_000_000


def require_rlbench():
    """Import RLBench's environment API or fail with what to install."""
    try:
        from rlbench.action_modes.action_mode import MoveArmThenGripper
        from rlbench.action_modes.arm_action_modes import EndEffectorPoseViaPlanning
        from rlbench.action_modes.gripper_action_modes import Discrete
        from rlbench.backend.utils import task_file_to_task_class
        from rlbench.environment import Environment
        from rlbench.observation_config import ObservationConfig
    except ImportError as err:
        raise ImportError(
            "RLBench evaluation needs CoppeliaSim 4.1, PyRep and RLBench, which pip cannot install here: "
            "download CoppeliaSim, export COPPELIASIM_ROOT (and LD_LIBRARY_PATH / QT_QPA_PLATFORM_PLUGIN_PATH), "
            "then `pip install git+https://github.com/stepjam/PyRep.git git+https://github.com/stepjam/RLBench.git`. "
            f"(import failed: {err})"
        ) from err
    return {"Environment": Environment, "MoveArmThenGripper": MoveArmThenGripper,
            "EndEffectorPoseViaPlanning": EndEffectorPoseViaPlanning, "Discrete": Discrete,
            "ObservationConfig": ObservationConfig, "task_file_to_task_class": task_file_to_task_class}


@dataclass
class RLBenchEvalConfig:
    """What :func:`evaluate_rlbench` runs.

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
    """``train_store``, else the ``data.root`` of the checkpoint's ``train_config.json`` if it is a store."""
    import json

    if train_store is not None:
        if not Path(train_store).is_dir():
            raise ValueError(f"train_store {train_store} is not a directory; pass the training episode store")
        return Path(train_store)
    cfg_file = Path(checkpoint) / "train_config.json"
    if not cfg_file.is_file():
        return None
    root = (json.loads(cfg_file.read_text()).get("data") or {}).get("root")
    return Path(root) if root and Path(root).is_dir() else None


def _observation_config(api: dict[str, Any], cfg: RLBenchEvalConfig):
    oc = api["ObservationConfig"]()
    oc.set_all(False)
    oc.gripper_pose = oc.gripper_open = oc.joint_velocities = True
    for cam in cfg.cameras:
        cam_cfg = getattr(oc, f"{cam}_camera")
        cam_cfg.rgb = cam_cfg.depth = True
        cam_cfg.depth_in_meters = True
        cam_cfg.image_size = (cfg.image_size, cfg.image_size)
    return oc


class PlannerKeyframeActor(KeyframeActor):
    """Keyframe control through RLBench's planner (:class:`pointact.envs.executor.RLBenchPlannerExecutor`,
    the env's own executor: one planner step per keypose); episode records also carry the env's
    planner error."""

    def __init__(self, predict: KeyposeFn, envs: list[RLBenchTaskEnv], max_keyframes: int) -> None:
        super().__init__(predict, max_keyframes=max_keyframes)
        self.envs = envs

    def episode_info(self, env_index: int) -> dict[str, Any]:
        return {**super().episode_info(env_index), "error": self.envs[env_index].error}


def evaluate_rlbench(checkpoint: str | Path, tasks: Sequence[str] | None = None, episodes_per_task: int = 100, *,
                     out_dir: str | Path = "runs/eval_rlbench", device: str = "cpu", seed: int = RLBENCH_EVAL_SEED_BASE,
                     episodes: int | None = None, progress: bool = True, **overrides: Any) -> dict[str, Any]:
    """Evaluate a keyframe checkpoint on RLBench (see the module docstring); returns the summary.

    ``episodes`` is an alias of ``episodes_per_task`` (the name ``pointact eval`` uses);
    ``max_steps`` of ``max_keyframes``; ``overrides``: other :class:`RLBenchEvalConfig` fields
    (``seeds``, ``train_store``, ...). The split is checked (:func:`check_eval_split`) before
    CoppeliaSim starts.
    """
    cfg = _eval_config(tasks, episodes_per_task, out_dir, seed, episodes, overrides)
    store = _training_store(checkpoint, cfg.train_store)
    if store is not None:
        check_eval_split(cfg.episode_seeds(), store)
    else:
        logger.warning("no training store found for %s (no data.root in its train_config.json): the evaluation "
                       "seeds are not checked against the training demos; pass train_store=...", checkpoint)
    api = require_rlbench()
    from tqdm import tqdm

    from pointact.data.processor import load_checkpoint_policy

    model = load_checkpoint_policy(checkpoint, device=device, legacy_cameras=cfg.cameras)
    model.processor.check_render(cfg.cameras, cfg.image_size, "the evaluation env")
    out = Path(cfg.out_dir)
    log = EpisodeLog(out / EPISODES_FILE)
    seeds = cfg.episode_seeds()
    # resume: episodes already run with the seeds of this split (another split's records are not reused)
    records = [r for r in log.load() if "seed" in r and 0 <= r.get("episode", -1) < len(seeds)
               and r["seed"] == seeds[r["episode"]]]
    done = {(r["task"], r["episode"]) for r in records}
    action_mode = api["MoveArmThenGripper"](arm_action_mode=api["EndEffectorPoseViaPlanning"](),
                                            gripper_action_mode=api["Discrete"]())
    env = api["Environment"](action_mode, obs_config=_observation_config(api, cfg), headless=cfg.headless)
    env.launch()
    try:
        for name in cfg.tasks:
            todo = [k for k in range(cfg.episodes_per_task) if (name, k) not in done]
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
    wanted = {(t, k) for t in cfg.tasks for k in range(cfg.episodes_per_task)}
    kept = sorted((r for r in records if (r["task"], r["episode"]) in wanted),
                  key=lambda r: (cfg.tasks.index(r["task"]), r["episode"]))
    protocol = EvalProtocol(episodes_per_task=cfg.episodes_per_task, max_steps=cfg.max_keyframes, parallel_envs=1,
                            first_seed=seeds[0], n_action_steps=1, videos_per_task=0)
    results = build_results(kept, label="policy", protocol={**protocol.to_dict(), "max_keyframes": cfg.max_keyframes,
                                                    "seeds": seeds},
                            env={"benchmark": "rlbench", "cameras": list(cfg.cameras), "image_size": cfg.image_size},
                            checkpoint=str(checkpoint))
    return write_results(results, out, chart=False)


def _eval_config(tasks: Sequence[str] | None, episodes_per_task: int, out_dir: str | Path, seed: int,
                 episodes: int | None, overrides: dict[str, Any]) -> RLBenchEvalConfig:
    """The :class:`RLBenchEvalConfig` of an :func:`evaluate_rlbench` call (the shared option names mapped)."""
    overrides.pop("n_action_steps", None)
    overrides.pop("videos_per_task", None)
    if overrides.get("max_steps") is not None:
        overrides["max_keyframes"] = overrides.pop("max_steps")
    overrides.pop("max_steps", None)
    return RLBenchEvalConfig(tasks=tuple(tasks) if tasks else HYBRIDVLA_TASKS,
                             episodes_per_task=episodes if episodes is not None else episodes_per_task,
                             seed=seed, out_dir=str(out_dir), **overrides)
