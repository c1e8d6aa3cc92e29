"""The keyframe oracle of Meta-World: the expert's own keyframes replayed through the keypoint executor.

For a ``(task, seed)`` the scripted expert runs once (states and object positions only, no
rendering), the keyframe rule (:func:`pointact.envs.metaworld.keyframes.metaworld_keyframes`)
picks its keyframes, and :class:`pointact.eval.keyframe.KeyframeActor` replays their poses
(:func:`pointact.eval.keyframe.expert_keypose_fn`) through the env's executor
(:class:`pointact.envs.metaworld.executor.MetaWorldExecutor`) on a fresh reset of the same seed,
under the evaluation's step and keyframe limits. A keyframe policy that predicts every keyframe
perfectly scores this: it is the ceiling of the keyframe path (rule + executor) on a task.

Every episode ends in one outcome (:data:`OUTCOMES`): ``success``; an executor failure by kind
(``unreachable``: the hand was blocked, ``timeout``, ``outside_workspace``, ``invalid``);
``keyframes_exhausted`` (every keypose reached, the task not done); ``max_keyframes`` (ran out of
predictions); ``step_limit``. Episodes whose expert failed are left out of the rates and counted
as ``expert_failures``.

:func:`run_keyframe_oracle` fans the jobs out over :class:`pointact.envs.pool.WorkerPool`;
``pointact bench keyframe-oracle`` (:mod:`pointact.cli.bench`) writes its JSON, markdown table and
chart, and ``pointact demo --head classification`` checks its tasks with it before training.

LIBERO (:func:`libero_oracle_episode`, ``benchmarks/libero_keyframe_oracle.py``): the same replay of
the scripted pick-and-place expert's keyframes (the collector's rule) from the drawn layout it ran on,
through the LIBERO OSC executor.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "OUTCOMES",
    "OracleConfig",
    "OracleWorker",
    "episode_outcome",
    "format_oracle_markdown",
    "libero_oracle_episode",
    "oracle_episode",
    "run_keyframe_oracle",
    "save_oracle_chart",
    "write_oracle_results",
]

#: The outcome of an oracle episode (see the module docstring).
OUTCOMES = ("success", "unreachable", "timeout", "outside_workspace", "invalid", "keyframes_exhausted",
            "max_keyframes", "step_limit")


@dataclass(frozen=True)
class OracleConfig:
    """What the oracle replays and under which limits.

    Attributes:
        seeds: episodes per task; seeds ``first_seed + k`` (the evaluation's layouts by default).
        first_seed: the first seed (default :data:`pointact.envs.metaworld.EVAL_SEED_BASE`).
        max_steps: the replay's step limit (the evaluation protocol's, 250).
        max_keyframes: predictions per episode (the keyframe evaluation's limit).
        post_success_steps: expert steps recorded after its first success (the collection's).
        bend_tol_cm: the rule's path-bend tolerance in cm (``None``: pauses and gripper changes only).
        contact_onsets: whether the rule adds the frames where an object starts to move.
        executor: overrides of :class:`pointact.envs.metaworld.executor.MetaWorldExecutorConfig`
            fields (``(name, value)`` pairs), e.g. ``(("approach", "unless_holding"),
            ("straight_line", False))`` for the executor before straight moves.
    """

    seeds: int = 10
    first_seed: int | None = None
    max_steps: int | None = None
    max_keyframes: int | None = None
    post_success_steps: int = 8
    bend_tol_cm: float | None = 1.0
    contact_onsets: bool = True
    executor: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        from dataclasses import fields

        from pointact.envs.metaworld.executor import MetaWorldExecutorConfig

        known = {f.name for f in fields(MetaWorldExecutorConfig)}
        unknown = sorted({k for k, _ in self.executor} - known)
        if unknown:
            raise ValueError(f"unknown executor setting(s) {unknown}; MetaWorldExecutorConfig has {sorted(known)}")
        self.executor_config()  # its own checks
        if self.seeds < 1:
            raise ValueError(f"the oracle needs seeds >= 1, got {self.seeds}")
        if self.bend_tol_cm is not None and not self.bend_tol_cm > 0:
            raise ValueError(f"bend_tol_cm must be > 0 cm (or None: no path bends), got {self.bend_tol_cm}")
        for name in ("max_steps", "max_keyframes"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")

    def executor_config(self) -> Any:
        """The :class:`pointact.envs.metaworld.executor.MetaWorldExecutorConfig` the replay runs."""
        from pointact.envs.metaworld.executor import MetaWorldExecutorConfig

        return MetaWorldExecutorConfig(**dict(self.executor))

    def resolved(self) -> OracleConfig:
        """The config with the evaluation's defaults filled in."""
        from dataclasses import replace

        from pointact.envs.metaworld import EVAL_SEED_BASE, METAWORLD_PROTOCOL
        from pointact.eval.keyframe import METAWORLD_MAX_KEYFRAMES

        return replace(self, first_seed=EVAL_SEED_BASE if self.first_seed is None else self.first_seed,
                       max_steps=self.max_steps or METAWORLD_PROTOCOL.max_steps,
                       max_keyframes=self.max_keyframes or METAWORLD_MAX_KEYFRAMES)


def episode_outcome(success: bool, info: Mapping[str, Any]) -> str:
    """The :data:`OUTCOMES` entry of a replayed episode from its ``KeyframeActor.episode_info``."""
    if success:
        return "success"
    if info.get("executor_failures"):
        return str(info["executor_failures"][-1]["kind"])
    reason = str(info.get("abort_reason") or "")
    if reason.startswith("idle"):
        return "keyframes_exhausted"
    if reason.startswith("max_keyframes"):
        return "max_keyframes"
    return "step_limit"


def oracle_episode(env: Any, seed: int, cfg: OracleConfig) -> dict[str, Any]:
    """Record the expert on ``env`` (a :class:`pointact.envs.metaworld.MetaWorldEnv`) at ``seed``,
    replay its keyframes on the same seed; the episode record (``task``, ``seed``, ``success``,
    ``steps``, ``expert_success``, ``expert_steps``, ``rule_keyframes``, ``outcome`` and the actor's
    episode info)."""
    from pointact.envs.metaworld.collect import record_expert_episode
    from pointact.envs.metaworld.keyframes import metaworld_keyframe_poses, metaworld_keyframes
    from pointact.eval.keyframe import KeyframeActor, expert_keypose_fn
    from pointact.eval.rollout import rollout

    ep = record_expert_episode(env, seed, cfg.post_success_steps, render=False)
    bend = None if cfg.bend_tol_cm is None else cfg.bend_tol_cm / 100.0
    keyframes = metaworld_keyframes(ep.state, ep.action, ep.objects if cfg.contact_onsets else None, bend_tol_m=bend)
    poses = metaworld_keyframe_poses(ep.state, ep.action)
    executor_cfg = cfg.executor_config()
    actor = KeyframeActor(expert_keypose_fn({0: [poses[k] for k in keyframes]}),
                          make_executor=lambda e: e.keypoint_executor(executor_cfg), max_keyframes=cfg.max_keyframes,
                          needs_images=False)
    (rec,) = rollout([env], [seed], actor, task=env.task, max_steps=cfg.max_steps)
    out = rec.to_dict()
    out.update(expert_success=bool(ep.success), expert_steps=ep.length, rule_keyframes=[int(k) for k in keyframes],
               outcome=episode_outcome(rec.success, rec.info))
    return out


class _DrawnLayout:
    """A :class:`pointact.envs.libero.env.LiberoEnv` whose ``reset`` starts from one drawn MuJoCo state
    (the rollout loop resets by seed, and LIBERO's seeds index the 50 standard init states)."""

    def __init__(self, env: Any, state: np.ndarray):
        self._env, self._state = env, state

    def reset(self, seed: int | None = None, render: bool = True):
        return self._env.reset(init_state=self._state, render=render)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)


def libero_oracle_episode(env: Any, seed: int, bend_tol_m: float | None = None,
                          post_success_steps: int | None = None) -> dict[str, Any]:
    """The LIBERO keyframe oracle on ``env`` (a :class:`pointact.envs.libero.env.LiberoEnv`): draw
    layout ``seed`` (:meth:`~pointact.envs.libero.env.LiberoEnv.reset_sampled`, the collector's draw),
    run the scripted expert without cameras, then replay the poses of its keyframes from the same
    drawn state under the suite's step limit, as ``pointact eval --env libero`` runs a
    classification-head checkpoint (the poses given, not predicted).

    ``bend_tol_m`` / ``post_success_steps``: the keyframe rule's path-bend tolerance and the expert
    steps recorded past the first success (``bend_tol_m=0``: pauses and gripper changes only, the
    importer's rule); ``None`` = the collector's
    (:data:`~pointact.envs.libero.keyframes.SCRIPTED_BEND_TOL_M`,
    :data:`~pointact.envs.libero.collect.COLLECT_POST_SUCCESS_STEPS`). The expert is the collector's
    (``LiberoCollectConfig().expert``). Returns ``task_id``, ``seed``,
    ``expert_success`` / ``expert_steps`` and, when the expert succeeded, ``rule_keyframes``,
    ``success``, ``steps``, ``outcome`` (:data:`OUTCOMES`) and the actor's episode info.
    """
    from pointact.envs.libero.collect import LiberoCollectConfig
    from pointact.envs.libero.expert import pick_place_goals, run_expert
    from pointact.envs.libero.keyframes import SCRIPTED_BEND_TOL_M, libero_keyframe_poses, libero_keyframes
    from pointact.eval.keyframe import KeyframeActor, expert_keypose_fn
    from pointact.eval.libero import LIBERO_MAX_KEYFRAMES
    from pointact.eval.rollout import rollout

    expert_cfg = LiberoCollectConfig().expert
    if post_success_steps is not None:
        expert_cfg = replace(expert_cfg, post_success_steps=post_success_steps)
    _, info = env.reset_sampled(seed, render=False)
    expert = run_expert(env, pick_place_goals(env.bddl_path), expert_cfg)
    out: dict[str, Any] = {"task_id": env.cfg.task_id, "seed": int(seed), "expert_success": bool(expert.success),
                           "expert_steps": expert.length}
    if not expert.success:
        return out
    keyframes = libero_keyframes(expert.proprio, expert.actions,
                                 bend_tol_m=SCRIPTED_BEND_TOL_M if bend_tol_m is None else bend_tol_m or None)
    poses = libero_keyframe_poses(expert.proprio, expert.actions)
    actor = KeyframeActor(expert_keypose_fn({0: [poses[k] for k in keyframes]}), max_keyframes=LIBERO_MAX_KEYFRAMES,
                          needs_images=False)
    (rec,) = rollout([_DrawnLayout(env, info["sampled_state"])], [seed], actor, task=env.task_name,
                     max_steps=env.cfg.episode_steps)
    out.update(rec.to_dict())
    out.update(task_id=env.cfg.task_id, rule_keyframes=[int(k) for k in keyframes],
               outcome=episode_outcome(rec.success, rec.info))
    return out


@dataclass
class OracleWorker:
    """Runs ``(task, seed)`` oracle jobs (a :class:`pointact.envs.pool.WorkerPool` worker): one torch
    thread, the simulator of the current task kept open between its jobs (one at a time: the jobs
    come task by task, and 50 open simulators would hold gigabytes)."""

    cfg: OracleConfig
    envs: dict[str, Any] = field(default_factory=dict, repr=False)

    def setup(self) -> None:
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:  # pragma: no cover - torch is a core dependency
            pass

    def __call__(self, job: tuple[str, int]) -> dict[str, Any]:
        from pointact.envs.metaworld import MetaWorldEnv, MetaWorldEnvConfig

        task, seed = job
        env = self.envs.get(task)
        if env is None:  # never rendered: the smallest camera setup
            self.close()
            env = self.envs[task] = MetaWorldEnv(MetaWorldEnvConfig(task=task, render_depth=False, image_size=16,
                                                                    cameras=("corner4",)))
        return oracle_episode(env, seed, self.cfg)

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


def run_keyframe_oracle(tasks: Sequence[str], cfg: OracleConfig | None = None, workers: int = 1,
                        progress: bool = False) -> dict[str, Any]:
    """The oracle on every task over ``cfg.seeds`` seeds: a results dict (the keyframe evaluation's
    :func:`pointact.eval.results.build_results` layout plus, per task, ``outcomes`` (counts by
    :data:`OUTCOMES`), ``expert_failures``, ``mean_rule_keyframes``; ``config`` and ``wall_s``)."""
    from tqdm.auto import tqdm

    from pointact.envs.metaworld import canonical_task_name
    from pointact.envs.pool import WorkerPool
    from pointact.eval.keyframe import add_keyframe_stats
    from pointact.eval.results import build_results

    cfg = (cfg or OracleConfig()).resolved()
    tasks = [canonical_task_name(t) for t in tasks]
    if not tasks:
        raise ValueError("the keyframe oracle needs at least one Meta-World task")
    jobs = [(t, cfg.first_seed + k) for t in tasks for k in range(cfg.seeds)]
    t0 = time.perf_counter()
    records: list[dict[str, Any]] = []
    with WorkerPool(OracleWorker(cfg), workers) as pool:
        for rec in tqdm(pool.imap(jobs), total=len(jobs), desc="keyframe oracle", unit="ep", disable=not progress):
            records.append(rec)
    kept = [r for r in records if r["expert_success"]]
    results = build_results(kept, label="oracle", protocol={"max_steps": cfg.max_steps,
                                                            "max_keyframes": cfg.max_keyframes},
                            env={"benchmark": "metaworld"}, config=asdict(cfg),
                            wall_s=time.perf_counter() - t0)
    add_keyframe_stats(results)
    for task in tasks:
        mine = [r for r in records if r["task"] == task]
        block = results["tasks"].setdefault(task, {"successes": 0, "trials": 0, "rate": 0.0, "ci_low": 0.0,
                                                   "ci_high": 0.0, "mean_keyframes": 0.0, "executor_failures": {}})
        outcomes = {o: sum(r["outcome"] == o for r in mine if r["expert_success"]) for o in OUTCOMES}
        block["outcomes"] = {o: n for o, n in outcomes.items() if n}
        block["expert_failures"] = sum(not r["expert_success"] for r in mine)
        block["mean_rule_keyframes"] = float(np.mean([len(r["rule_keyframes"]) for r in mine]))
    results["tasks"] = {t: results["tasks"][t] for t in tasks}  # the requested order
    results["mean_success"] = float(np.mean([b["rate"] for b in results["tasks"].values()]))
    for task, b in results["tasks"].items():
        logger.info("%s: oracle %d/%d, %.1f keyframes per episode, %s", task, b["successes"], b["trials"],
                    b["mean_keyframes"], b["outcomes"])
    return results


def _failures_cell(block: Mapping[str, Any]) -> str:
    fails = {o: n for o, n in block.get("outcomes", {}).items() if o != "success"}
    if block.get("expert_failures"):
        fails["expert failed"] = block["expert_failures"]
    return ", ".join(f"{o.replace('_', ' ')} {n}" for o, n in fails.items()) or "-"


def format_oracle_markdown(results: Mapping[str, Any], baseline: Mapping[str, Any] | None = None) -> str:
    """A markdown table: task, (baseline success), success, keyframes per episode, failures by kind."""
    base = (baseline or {}).get("tasks", {})
    head = "| task | " + ("before | " if baseline else "") + "oracle success | keyframes / episode | failures |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for task, b in results["tasks"].items():
        before = ""
        if baseline:
            bb = base.get(task)
            before = f"{bb['successes']}/{bb['trials']} | " if bb else "- | "
        lines.append(f"| {task} | {before}{b['successes']}/{b['trials']} ({100 * b['rate']:.0f}%) | "
                     f"{b['mean_keyframes']:.1f} | {_failures_cell(b)} |")
    passed = sum(b["rate"] >= 0.9 for b in results["tasks"].values())
    summary = "| **mean** | " + (f"{100 * baseline['mean_success']:.0f}% | " if baseline else "")
    lines.append(summary + f"{100 * results['mean_success']:.0f}% | | tasks at >= 90%: {passed}/{len(results['tasks'])}"
                 + (f" (before: {sum(b['rate'] >= 0.9 for b in base.values())})" if baseline else "") + " |")
    return "\n".join(lines)


def save_oracle_chart(results: Mapping[str, Any], path: str | Path,
                      baseline: Mapping[str, Any] | None = None) -> Path:
    """The oracle's success per task (bars with 95% Wilson intervals; ``baseline`` as a second bar)."""
    from pointact.eval.plots import save_success_chart

    rows = {"oracle": dict(results["tasks"])}
    if baseline is not None:
        rows = {"before": {t: baseline["tasks"][t] for t in results["tasks"] if t in baseline["tasks"]},
                "after": rows["oracle"]}
    return save_success_chart(rows, path, title="Meta-World keyframe oracle: success (95% Wilson CI)")


def write_oracle_results(results: dict[str, Any], out_dir: str | Path,
                         baseline: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """Write ``oracle.json``, ``oracle.md`` and ``oracle.png`` into ``out_dir``; their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "oracle.json", "markdown": out / "oracle.md", "chart": out / "oracle.png"}
    save_oracle_chart(results, paths["chart"], baseline)
    paths["json"].write_text(json.dumps(results, indent=2))
    paths["markdown"].write_text(format_oracle_markdown(results, baseline) + "\n")
    return paths
