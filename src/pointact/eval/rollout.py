"""The one rollout loop: N environments in lockstep driven by an actor, and the benchmark protocol.

An **actor** decides every low-level action of every environment:

.. code-block:: python

    class Actor(Protocol):
        def reset(self, num_envs: int) -> None: ...
        def act(self, observations: Sequence[dict], envs: Sequence[Env]) -> np.ndarray: ...
        def episode_info(self, env_index: int) -> dict[str, Any]: ...

- ``reset(num_envs)`` is called once per wave, before the first ``act``; every env starts an
  episode then.
- ``act(observations, envs)`` is called once per control step and returns float32
  ``(num_envs, action_dim)``: this step's action of every env. ``observations`` is a
  :class:`StepObservations`: ``observations.active`` are the envs still running (the rows of the
  others are ignored), ``observations[i]`` is env ``i``'s raw observation (the dict of
  :mod:`pointact.envs.base`), **rendered on first access** — an actor reads only the
  observations it needs this step (a chunk actor: the envs that replan), so cameras render only
  there; ``observations.state(i)`` is the proprioceptive state without rendering. ``envs[i]`` is
  the environment itself (experts read privileged state from it; a keypoint executor may read
  the hand pose).
- ``episode_info(env_index)`` after the episode: extra fields of that episode's record (may be
  ``{}``), e.g. the number of chunks or keyframes predicted. The loop also reads it after every
  step: an actor ends an episode early, as a failure, by setting ``episode_info(i)["aborted"]``
  (e.g. its executor could not reach a pose) and says why in ``"abort_reason"``; both stay in the
  record (that step's action was still executed; success counts only if the goal held by then).
- optional ``annotate_frame(env_index, frame, env) -> frame``: draws into a recorded video frame
  (``(H, W, 3)`` uint8), e.g. the predicted target pose.

:class:`ChunkActor` executes action chunks through a policy's own per-env chunk queue
(``InferencePolicy.select_action``); :class:`ChunkFunctionPolicy` gives a plain
``fn(observations) -> (B, H, A)`` chunk function the same queue.

:func:`rollout` runs one wave (one episode per env, in lockstep) and returns an
:class:`EpisodeRecord` per env: success (the goal held at some step), length (steps executed)
and the actor's ``episode_info``. :func:`run_episodes` runs the waves (:class:`Wave`, the work
list :func:`work_waves`) of an :class:`~pointact.envs.base.EvalProtocol` over tasks, all of them or
a shard's part (:mod:`pointact.eval.shard`); :mod:`pointact.eval.results` writes them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pointact.envs.base import Env, EvalProtocol
from pointact.policy.action_queue import ChunkQueuePolicy

logger = logging.getLogger(__name__)

__all__ = [
    "Actor",
    "ChunkActor",
    "ChunkFunctionPolicy",
    "EpisodeRecord",
    "NonFiniteActionError",
    "StepObservations",
    "Wave",
    "rollout",
    "run_episodes",
    "run_task_episodes",
    "summarize_episodes",
    "task_waves",
    "work_waves",
]


class NonFiniteActionError(ValueError):
    """The policy returned NaN / inf actions during a rollout (raised before any env steps them)."""


# ------------------------------------------------------------------------------ actors
@runtime_checkable
class Actor(Protocol):
    """Decides the low-level actions of ``num_envs`` environments (see the module docstring)."""

    def reset(self, num_envs: int) -> None: ...

    def act(self, observations: Sequence[dict], envs: Sequence[Env]) -> np.ndarray: ...

    def episode_info(self, env_index: int) -> dict[str, Any]: ...


class StepObservations(Sequence):
    """This step's observations of a wave: ``[i]`` renders env ``i``'s cameras on first access.

    ``active``: indices of the envs whose episode is running; ``[i]`` of a finished env is None.
    """

    def __init__(self, envs: Sequence[Env]) -> None:
        self._envs = envs
        self._cheap: list[dict[str, Any] | None] = [None] * len(envs)
        self._full: list[dict[str, Any] | None] = [None] * len(envs)
        self.active: list[int] = []

    def _set(self, i: int, cheap_obs: dict[str, Any]) -> None:
        self._cheap[i], self._full[i] = cheap_obs, None

    def _finish(self, i: int) -> None:
        self._cheap[i] = self._full[i] = None
        self.active.remove(i)

    def __len__(self) -> int:
        return len(self._envs)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[k] for k in range(len(self))[i]]
        if self._cheap[i] is None:
            return None
        if self._full[i] is None:
            self._full[i] = self._envs[i].observe(render=True)
        return self._full[i]

    def __iter__(self) -> Iterator[dict[str, Any] | None]:
        return (self[i] for i in range(len(self)))

    def state(self, i: int) -> np.ndarray:
        """Env ``i``'s proprioceptive state (no rendering)."""
        obs = self._cheap[i]
        if obs is None:
            raise ValueError(f"env {i}'s episode has ended")
        return obs["state"]


class ChunkActor:
    """Action chunks through a policy's own per-env chunk queue.

    ``policy``: anything with ``reset(num_envs, n_action_steps)``,
    ``select_action(observations, env_indices) -> (num_envs, A)`` and an ``action_queue``
    (:class:`pointact.policy.action_queue.ActionQueue`): a loaded checkpoint
    (:class:`pointact.data.inference.InferencePolicy`) or a :class:`ChunkFunctionPolicy`.
    ``n_action_steps`` overrides the policy's replanning horizon. ``episode_info``:
    ``{"chunks": n}``, the chunks predicted in that episode.
    """

    def __init__(self, policy: Any, n_action_steps: int | None = None) -> None:
        self.policy = policy
        self.n_action_steps = n_action_steps

    def reset(self, num_envs: int) -> None:
        self.policy.reset(num_envs, self.n_action_steps)

    def act(self, observations: Sequence[dict], envs: Sequence[Env]) -> np.ndarray:
        return np.asarray(self.policy.select_action(observations, _active(observations)), np.float32)

    def episode_info(self, env_index: int) -> dict[str, Any]:
        return {"chunks": int(self.policy.action_queue.chunks[env_index])}


def _active(observations: Sequence[dict | None]) -> list[int]:
    active = getattr(observations, "active", None)
    return list(active) if active is not None else [i for i, o in enumerate(observations) if o is not None]


class ChunkFunctionPolicy(ChunkQueuePolicy):
    """A plain chunk function ``fn(observations: list[dict]) -> float32 (B, H, A)`` acting through the
    same per-env queue as a loaded checkpoint (:class:`~pointact.policy.action_queue.ChunkQueuePolicy`):
    env ``i``'s observation goes to ``fn`` (batched with the other envs that replan) when its
    ``n_action_steps`` queued actions are spent."""

    def __init__(self, fn: Callable[[list[dict[str, Any]]], np.ndarray], n_action_steps: int) -> None:
        super().__init__(n_action_steps)
        self.fn = fn

    def predict(self, observations: Sequence[dict[str, Any]]) -> np.ndarray:
        return self.fn(list(observations))


# ------------------------------------------------------------------------------ the loop
@dataclass
class EpisodeRecord:
    """One finished episode: ``success`` (the goal held at some step), ``steps`` executed, the
    reset info's ``instruction``, the actor's ``info`` and the video ``frames`` if recorded."""

    task: str
    seed: int
    success: bool = False
    steps: int = 0
    instruction: str = ""
    info: dict[str, Any] = field(default_factory=dict)
    frames: list[np.ndarray] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"task": self.task, "seed": int(self.seed), "success": bool(self.success), "steps": int(self.steps),
                "instruction": self.instruction, **self.info}


def rollout(envs: Sequence[Env], seeds: Sequence[int], actor: Actor, *, task: str = "",
            max_steps: int | None = None, record_video: int = 0) -> list[EpisodeRecord]:
    """One episode per env (env ``i`` reset with ``seeds[i]``), all in lockstep, until every one ended.

    An episode ends when the env terminates (success, if it ends episodes there) or truncates
    (its own limit), after ``max_steps`` steps, or when the actor aborts it
    (``actor.episode_info(i)["aborted"]``, a failure unless the goal already held). The first
    ``record_video`` envs keep an RGB frame per step (:meth:`Env.render_rgb`, drawn into by the
    actor's ``annotate_frame`` if it has one).
    """
    if len(envs) != len(seeds) or not envs:
        raise ValueError(f"need one seed per env and at least one env, got {len(envs)} envs, {len(seeds)} seeds")
    n = len(envs)
    records = [EpisodeRecord(task=task, seed=int(s), frames=[] if i < record_video else None)
               for i, s in enumerate(seeds)]
    actor.reset(n)
    annotate = getattr(actor, "annotate_frame", None)
    obs = StepObservations(envs)
    for i, (env, seed) in enumerate(zip(envs, seeds)):
        first, info = env.reset(seed=int(seed), render=False)
        records[i].instruction = str(info.get("instruction", first.get("instruction", "")))
        obs._set(i, first)
        obs.active.append(i)
    while obs.active:
        actions = np.asarray(actor.act(obs, envs), dtype=np.float32)
        dims = {int(envs[i].action_dim) for i in obs.active}
        if actions.ndim != 2 or actions.shape[0] != n or actions.shape[1] not in dims:
            raise ValueError(f"the actor must return ({n}, action_dim={sorted(dims)}) actions, got {actions.shape}")
        bad = [i for i in obs.active if not np.isfinite(actions[i]).all()]
        if bad:  # before any env steps: a NaN reaching an env would come back as a NaN state, blamed on the observation
            i = bad[0]
            raise NonFiniteActionError(
                f"the policy returned non-finite actions (NaN or inf) for task {task!r}, seed {records[i].seed}, at "
                f"step {records[i].steps + 1}: {actions[i].tolist()}; the checkpoint's weights or normalisation "
                "statistics may hold NaN / inf, or the model diverged on this observation")
        for i in list(obs.active):
            env, rec = envs[i], records[i]
            o, _, terminated, truncated, info = env.step(actions[i], render=False)
            rec.steps += 1
            if rec.frames is not None:
                frame = env.render_rgb()
                rec.frames.append(annotate(i, frame, env) if annotate is not None else frame)
            if info["success"]:
                rec.success = True
            if (terminated or truncated or (max_steps is not None and rec.steps >= max_steps)
                    or (actor.episode_info(i) or {}).get("aborted")):
                obs._finish(i)
            else:
                obs._set(i, o)
    for i, rec in enumerate(records):
        rec.info = dict(actor.episode_info(i) or {})
    return records


@dataclass(frozen=True)
class Wave:
    """Episodes of one task run in lockstep (one batched inference per replanning step): the unit
    of work of the shared loop, which a shard (:mod:`pointact.eval.shard`) takes whole.

    ``task_index``: the task's place in the evaluated list (its seeds' block); ``start``: the
    task's episode index of the wave's first episode (the first ``videos_per_task`` are recorded).
    """

    task: str
    task_index: int
    start: int
    seeds: tuple[int, ...]

    def keys(self) -> list[tuple[str, int]]:
        """The ``(task, seed)`` of the wave's episodes (their records' ``task`` and ``seed``)."""
        return [(self.task, int(s)) for s in self.seeds]


def task_waves(task: str, task_index: int, protocol: EvalProtocol) -> list[Wave]:
    """Task ``task``'s episodes (seeds ``protocol.task_seeds(task_index)``) in waves of ``parallel_envs``."""
    seeds = protocol.task_seeds(task_index)
    return [Wave(task, task_index, start, tuple(seeds[start : start + protocol.parallel_envs]))
            for start in range(0, len(seeds), protocol.parallel_envs)]


def work_waves(tasks: Sequence[str], protocol: EvalProtocol) -> list[Wave]:
    """The work list of ``tasks`` under ``protocol``: every task's :func:`task_waves`, task-major."""
    return [w for ti, task in enumerate(tasks) for w in task_waves(task, ti, protocol)]


def run_task_episodes(make_env: Callable[[str], Env], task: str, task_index: int, actor: Actor,
                      protocol: EvalProtocol, *, record_videos: bool = True,
                      on_wave: Callable[[list[EpisodeRecord]], None] | None = None,
                      waves: Sequence[Wave] | None = None) -> list[EpisodeRecord]:
    """Task ``task``'s episodes (seeds ``protocol.task_seeds(task_index)``) in waves of
    ``parallel_envs`` fresh envs; ``on_wave`` gets the records so far after each wave.
    ``waves``: only these of the task's :func:`task_waves` (a shard's part)."""
    records: list[EpisodeRecord] = []
    for wave in task_waves(task, task_index, protocol) if waves is None else waves:
        record = max(0, protocol.videos_per_task - wave.start) if record_videos else 0
        envs: list[Env] = []
        try:
            envs = [make_env(task) for _ in wave.seeds]
            records += rollout(envs, wave.seeds, actor, task=task, max_steps=protocol.max_steps, record_video=record)
        finally:
            for env in envs:
                env.close()
        if on_wave is not None:
            on_wave(records)
    return records


def waves_by_task(waves: Sequence[Wave]) -> dict[tuple[str, int], list[Wave]]:
    """``waves`` grouped by ``(task, task_index)``, in the order of each task's first wave."""
    out: dict[tuple[str, int], list[Wave]] = {}
    for w in waves:
        out.setdefault((w.task, w.task_index), []).append(w)
    return out


def run_episodes(make_env: Callable[[str], Env], tasks: Sequence[str], actor: Actor, protocol: EvalProtocol, *,
                 record_videos: bool = True, progress: bool = True, label: str = "policy",
                 on_task: Callable[[str, list[EpisodeRecord]], None] | None = None,
                 waves: Sequence[Wave] | None = None) -> dict[str, list[EpisodeRecord]]:
    """Every task's ``protocol.task_seeds`` (:func:`run_task_episodes`, task ``i`` of the list
    with seeds of index ``i``); records per task.

    ``make_env(task)`` builds one environment; a wave's envs are closed after it. ``on_task`` is
    called with each finished task's records (logging). ``waves``: only these waves of the work
    list :func:`work_waves` (a shard's part); tasks without one are left out.
    """
    from tqdm.auto import tqdm

    groups = waves_by_task(work_waves(tasks, protocol) if waves is None else waves)
    out: dict[str, list[EpisodeRecord]] = {}
    bar = tqdm(total=sum(len(w.seeds) for ws in groups.values() for w in ws), desc=f"eval {label}", unit="ep",
               disable=not progress)
    try:
        for (task, ti), group in groups.items():
            def wave_done(records: list[EpisodeRecord], task: str = task, before: int = bar.n) -> None:
                bar.update(before + len(records) - bar.n)
                bar.set_postfix(task=task, success=f"{np.mean([r.success for r in records]):.2f}")

            out[task] = run_task_episodes(make_env, task, ti, actor, protocol, record_videos=record_videos,
                                          on_wave=wave_done, waves=group)
            if on_task is not None:
                on_task(task, out[task])
    finally:
        bar.close()
    return out


def evaluate_episodes(make_env: Callable[[str], Env], tasks: Sequence[str], actor: Actor, protocol: EvalProtocol, *,
                      env: dict[str, Any], out_dir: Any = None, label: str = "policy", progress: bool = True,
                      n_action_steps: int | None = None, chart_title: str = "success rate (95% Wilson CI)",
                      waves: Sequence[Wave] | None = None, **extra: Any) -> dict[str, Any]:
    """:func:`run_episodes`, then the results (:func:`pointact.eval.results.build_results`),
    written with videos and chart into ``out_dir`` when given.

    ``env``: the ``env`` block (benchmark name and settings; the tasks are filled in).
    ``n_action_steps``: the executed steps per chunk, recorded in the protocol block.
    ``waves``: only these waves of the work list (a shard's part).
    """
    import time

    t0 = time.perf_counter()
    by_task = run_episodes(make_env, tasks, actor, protocol, record_videos=out_dir is not None, progress=progress,
                           label=label, on_task=log_task_result, waves=waves)
    return summarize_episodes(by_task, protocol, env=env, out_dir=out_dir, label=label, n_action_steps=n_action_steps,
                              chart_title=chart_title, wall_s=time.perf_counter() - t0, **extra)


def log_task_result(task: str, records: list[EpisodeRecord]) -> None:
    """One log line per finished task: successes out of episodes."""
    k = sum(r.success for r in records)
    logger.info("%s: %d/%d success (%.0f%%)", task, k, len(records), 100 * k / len(records))


def summarize_episodes(by_task: dict[str, list[EpisodeRecord]], protocol: EvalProtocol, *, env: dict[str, Any],
                       out_dir: Any = None, label: str = "policy", n_action_steps: int | None = None,
                       chart_title: str = "success rate (95% Wilson CI)", wall_s: float = 0.0,
                       **extra: Any) -> dict[str, Any]:
    """The results of finished episodes (tasks in ``by_task``'s order), written with videos and
    chart into ``out_dir`` when given; the second half of :func:`evaluate_episodes`."""
    from pointact.eval.results import build_results, save_episode_videos, write_results

    records = [r for rs in by_task.values() for r in rs]
    videos = save_episode_videos(records, out_dir) if out_dir is not None else {}
    n_exec = n_action_steps or protocol.n_action_steps
    results = build_results(
        [r.to_dict() for r in records], label=label, videos=videos,
        protocol={**protocol.to_dict(), "n_action_steps": n_exec}, env=env,
        # flat copies of the protocol, read by older consumers (examples/served_vs_eval.py)
        episodes_per_task=protocol.episodes_per_task, n_action_steps=n_exec, max_episode_steps=protocol.max_steps,
        first_seed=protocol.first_seed, wall_s=wall_s, **extra)
    if out_dir is not None:
        write_results(results, out_dir, chart_title=chart_title)
    return results
