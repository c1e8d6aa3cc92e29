"""Keyframe control: a keypose policy + a keypoint executor as a rollout actor, and its evaluation.

:class:`KeyframeActor` follows the rollout actor protocol (``reset`` / ``act`` / ``episode_info``)
of the shared batched loop: per environment it asks the policy for the next keyframe pose once
(one batched prediction for all environments that need one this step, rendering only those),
hands it to a :class:`pointact.envs.executor.KeypointExecutor` that emits low-level actions until
the pose is reached (then the gripper is actuated) or fails, and then predicts again.

An executor error (a pose outside the workspace, unreachable, timed out) is recorded in the
episode's :meth:`KeyframeActor.episode_info` and ends the episode as a failure
(``info["aborted"]``); it never raises out of :meth:`KeyframeActor.act`.

:func:`pointact.eval.control.checkpoint_control` gives a classification-head checkpoint this
control in every benchmark runner; :func:`finish_keyframe_results` adds keyframes per episode and
executor failures to its results (:func:`add_keyframe_stats`); GIFs draw the predicted target pose
and its anchor point into the frames (:meth:`KeyframeActor.annotate_frame`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointact.envs.executor import ExecutorError, KeypointExecutor, KeyPose

logger = logging.getLogger(__name__)

__all__ = [
    "METAWORLD_MAX_KEYFRAMES",
    "KeyframeActor",
    "KeyposeFn",
    "add_keyframe_stats",
    "draw_keypose",
    "env_keypoint_executor",
    "expert_keypose_fn",
    "finish_keyframe_results",
    "format_keyframe_table",
    "policy_keyframe_actor",
    "policy_keypose_fn",
]

#: Predictions per Meta-World episode before keyframe control ends it (the evaluation's and the oracle's limit):
#: the keyframe rule gives up to ~20 on the longest tasks (pick-out-of-hole, handle-pull).
METAWORLD_MAX_KEYFRAMES = 24

#: ``fn(observations) -> (keyposes (B, 7) [xyz, euler, open], anchors (B, 3) metres or None)``.
KeyposeFn = Callable[[list[dict[str, Any]]], tuple[np.ndarray, np.ndarray | None]]


def policy_keypose_fn(model: Any) -> KeyposeFn:
    """A loaded classification-head checkpoint (``pointact.data.InferencePolicy``) as a keypose
    function: observations -> its processor -> one batched prediction (+ anchor points)."""
    import torch

    if getattr(model.policy.config, "head", None) != "classification":
        raise ValueError("keyframe control needs a checkpoint with the classification head "
                         f"(policy.head='classification'); this one has {getattr(model.policy.config, 'head', None)!r}")

    def fn(observations: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
        batch = model.batch(observations)
        with torch.no_grad():
            poses, anchors = model.policy.predict_keyposes(batch)
        return poses[:, 0].cpu().numpy(), anchors[:, 0].cpu().numpy()

    return fn


def expert_keypose_fn(keyposes: dict[int, list[np.ndarray]]) -> KeyposeFn:
    """Replays given keypose sequences (``{env_index: [pose (7,), ...]}``, e.g. discovered on the
    expert's own episode of the same seed): an upper bound of the keyframe path (executor + rule).
    Environments past their last pose get the last one again. Observations must carry
    ``"env_index"``."""
    counters: dict[int, int] = {}

    def fn(observations: list[dict[str, Any]]) -> tuple[np.ndarray, None]:
        out = []
        for o in observations:
            i = int(o["env_index"])
            k = counters.get(i, 0)
            seq = keyposes[i]
            out.append(seq[min(k, len(seq) - 1)])
            counters[i] = k + 1
        return np.stack(out).astype(np.float32), None

    return fn


def env_keypoint_executor(env: Any) -> KeypointExecutor:
    """The environment's own keypoint executor (``env.keypoint_executor()``: Meta-World, LIBERO, RLBench)."""
    make = getattr(env, "keypoint_executor", None)
    if make is None:
        raise TypeError(f"{type(env).__name__} has no keypoint_executor(); pass KeyframeActor(make_executor=...) "
                        "with an executor of pointact.envs.executor for this robot")
    return make()


class KeyframeActor:
    """Keyframe control of a batch of environments (the rollout actor protocol).

    Args:
        predict: the keypose function (:func:`policy_keypose_fn`).
        make_executor: ``env -> KeypointExecutor`` (default: the env's own,
            :func:`env_keypoint_executor`).
        max_keyframes: predictions per episode before it is ended (a policy that keeps predicting
            poses it is already at, or wanders).
        max_idle_predictions: consecutive predictions that ask for no motion (already reached,
            same gripper) before the episode is ended.
        needs_images: whether ``predict`` reads the rendered observation; ``False`` (a replay of
            known poses, :func:`expert_keypose_fn`) gives it ``{"state", "env_index"}`` only and
            nothing is rendered.
    """

    def __init__(self, predict: KeyposeFn, make_executor: Callable[[Any], KeypointExecutor] | None = None,
                 max_keyframes: int = METAWORLD_MAX_KEYFRAMES, max_idle_predictions: int = 3,
                 needs_images: bool = True):
        if max_keyframes < 1 or max_idle_predictions < 1:
            raise ValueError(f"max_keyframes and max_idle_predictions must be >= 1, got {max_keyframes}, "
                             f"{max_idle_predictions}")
        self.predict = predict
        self.make_executor = make_executor or env_keypoint_executor
        self.max_keyframes = int(max_keyframes)
        self.max_idle_predictions = int(max_idle_predictions)
        self.needs_images = bool(needs_images)
        self._executors: list[KeypointExecutor | None] = []
        self._info: list[dict[str, Any]] = []

    def reset(self, num_envs: int) -> None:
        """Forget all episodes; the next :meth:`act` starts ``num_envs`` new ones."""
        n = int(num_envs)
        self._executors = [None] * n
        self._busy = [False] * n  # an executor is moving toward a pose
        self._ended = [False] * n
        self._idle = [0] * n
        self._steps = [0] * n  # act calls so far (the step a prediction is made at)
        self._info = [{"keyframes": 0, "targets": [], "anchors": [], "target_steps": [], "executor_failures": [],
                       "aborted": False, "abort_reason": None} for _ in range(n)]

    def episode_info(self, env_index: int) -> dict[str, Any]:
        """Per-episode extras: ``keyframes`` (predictions made), ``targets`` ([x, y, z, open] per
        prediction), ``anchors`` (metres), ``target_steps`` (step of each prediction),
        ``executor_failures`` ([{kind, message, keyframe}]), ``aborted`` / ``abort_reason``."""
        return self._info[env_index]

    def current_target(self, env_index: int) -> tuple[np.ndarray, np.ndarray | None] | None:
        """The last predicted pose ``[x, y, z, open]`` and its anchor ``(3,)`` (for drawing), or None."""
        info = self._info[env_index]
        if not info["targets"]:
            return None
        anchor = np.asarray(info["anchors"][-1]) if info["anchors"] else None
        return np.asarray(info["targets"][-1]), anchor

    def annotate_frame(self, env_index: int, frame: np.ndarray, env: Any) -> np.ndarray:
        """A recorded video frame with the current target and its anchor drawn (:func:`draw_keypose`)."""
        target = self.current_target(env_index)
        return draw_keypose(frame, env, *target) if target is not None else frame

    def act(self, observations: Sequence[dict], envs: Sequence[Any]) -> np.ndarray:
        """``(num_envs, action_dim)`` float32 low-level actions for this step (ended / aborted slots:
        the executor's hold command)."""
        n = len(self._executors)
        if len(observations) != n or len(envs) != n:
            raise ValueError(f"act got {len(observations)} observations / {len(envs)} envs for {n} episodes; "
                             "call reset(num_envs) first")
        for i in range(n):
            if self._executors[i] is None:
                self._executors[i] = self.make_executor(envs[i])
        active = getattr(observations, "active", None)  # the shared loop's StepObservations
        running = set(range(n)) if active is None else set(active)
        # an ended slot's command is not sent (the executor gets no state for it)
        actions = [self._executors[i].hold(_state(observations, i) if i in running else None, self._held_open(i))
                   for i in range(n)]
        for i in set(range(n)) - running:
            self._ended[i] = True
        pending = [i for i in range(n) if not (self._ended[i] or self._info[i]["aborted"])]
        for _ in range(2):  # a reached pose is followed by a fresh prediction in the same step
            need = [i for i in pending if not self._busy[i]]
            if need:
                self._predict(need, observations, envs)
            reached = []
            for i in pending:
                if self._info[i]["aborted"]:
                    continue
                try:
                    a = self._executors[i].command(_state(observations, i))
                except ExecutorError as err:
                    self._fail(i, err)
                    continue
                if a is None:  # reached and gripper actuated
                    self._busy[i] = False
                    reached.append(i)
                else:
                    self._idle[i] = 0
                    actions[i] = a
            pending = reached
        for i in pending:  # a fresh pose that was reached at once: nothing to do this step
            self._idle[i] += 1
            if self._idle[i] >= self.max_idle_predictions:
                self._abort(i, "idle: the policy keeps predicting the pose the hand is at")
        for i in range(n):
            self._steps[i] += 1
        return np.stack(actions).astype(np.float32)

    # ------------------------------------------------------------------ internals
    def _held_open(self, i: int) -> bool:
        targets = self._info[i]["targets"]
        return bool(targets[-1][-1] > 0.5) if targets else True

    def _abort(self, i: int, reason: str) -> None:
        self._info[i]["aborted"] = True
        self._info[i]["abort_reason"] = reason
        self._busy[i] = False

    def _fail(self, i: int, err: ExecutorError) -> None:
        info = self._info[i]
        info["executor_failures"].append({"kind": err.kind, "message": str(err), "keyframe": info["keyframes"]})
        self._abort(i, f"executor: {err.kind}")

    def _predict(self, need: list[int], observations: Sequence[dict], envs: Sequence[Any]) -> None:
        for i in need:
            if self._info[i]["keyframes"] >= self.max_keyframes:
                self._abort(i, f"max_keyframes: {self.max_keyframes} predictions")
        need = [i for i in need if not self._info[i]["aborted"]]
        if not need:
            return
        full = []
        for i in need:
            if not self.needs_images:
                full.append({"state": _state(observations, i), "env_index": i})
                continue
            o = observations[i]  # StepObservations render here, on first access
            if "images" not in o and hasattr(envs[i], "observe"):  # a loop that stepped without rendering
                o = envs[i].observe(render=True)
            full.append({**o, "env_index": i})
        poses, anchors = self.predict(full)
        poses = np.asarray(poses, np.float32).reshape(len(need), -1)
        for row, i in enumerate(need):
            info = self._info[i]
            info["keyframes"] += 1
            pose = poses[row]
            info["targets"].append([float(v) for v in pose[:3]] + [float(pose[-1] > 0.5)])
            info["target_steps"].append(self._steps[i])
            if anchors is not None:
                info["anchors"].append([float(v) for v in np.asarray(anchors)[row]])
            try:
                self._executors[i].start(KeyPose.from_action(pose), np.asarray(full[row]["state"], np.float64))
            except ExecutorError as err:
                self._fail(i, err)
                continue
            self._busy[i] = True


def _state(observations: Sequence[dict], i: int) -> np.ndarray:
    """Env ``i``'s proprioceptive state without rendering (``StepObservations.state``) where the loop offers it."""
    if hasattr(observations, "state"):
        return np.asarray(observations.state(i), np.float64)
    return np.asarray(observations[i]["state"], np.float64)


def draw_keypose(frame: np.ndarray, env: Any, pose: np.ndarray, anchor: np.ndarray | None,
                 cam: str | None = None) -> np.ndarray:
    """``frame (H, W, 3)`` uint8 of ``cam`` with the target position (a ring: green open, red closed)
    and its anchor point (a blue dot) projected into it (``env.intrinsics(cam)``, ``env.camera_extrinsics(cam)``)."""
    from pointact.geometry.camera import project_points

    cam = cam or env.cfg.cameras[0]
    out = np.array(frame, copy=True)
    pts = [np.asarray(pose[:3], np.float64)] + ([np.asarray(anchor, np.float64)] if anchor is not None else [])
    uv, z = project_points(np.stack(pts), env.intrinsics(cam), env.camera_extrinsics(cam))
    h, w = out.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    colours = [(40, 220, 40) if pose[-1] > 0.5 else (230, 40, 40), (40, 90, 255)]
    for k, ((u, v), depth) in enumerate(zip(uv, z)):
        if depth <= 0:
            continue
        r2 = (xx - u) ** 2 + (yy - v) ** 2
        radius = max(2.0, h / 40)
        mask = (r2 <= (radius + 1) ** 2) & (r2 >= (radius - 1) ** 2) if k == 0 else r2 <= (radius * 0.6) ** 2
        out[mask] = colours[k]
    return out


def policy_keyframe_actor(model: Any, max_keyframes: int = METAWORLD_MAX_KEYFRAMES) -> KeyframeActor:
    """Keyframe control by a loaded classification-head checkpoint (``InferencePolicy.from_checkpoint``)."""
    return KeyframeActor(policy_keypose_fn(model), max_keyframes=max_keyframes)


def finish_keyframe_results(results: dict[str, Any], out_dir: str | Path | None) -> dict[str, Any]:
    """A keyframe evaluation's results with :func:`add_keyframe_stats`, logged per task and written
    again to ``results.json`` in ``out_dir`` when given (the chart is already drawn)."""
    from pointact.eval.results import write_results

    add_keyframe_stats(results)
    for task, r in results["tasks"].items():
        logger.info("%s: %.1f keyframes/episode, executor failures %s", task, r["mean_keyframes"],
                    r["executor_failures"] or "none")
    if out_dir is not None:
        write_results(results, out_dir, chart=False)
    return results


def add_keyframe_stats(results: dict[str, Any]) -> dict[str, Any]:
    """Per task of a keyframe evaluation's ``results`` (in place, from its ``episodes``):
    ``keyframes_per_episode``, ``mean_keyframes``, ``executor_failures`` (counts by kind) and
    ``aborted`` (each episode's abort reason or None)."""
    by_task: dict[str, list[Mapping[str, Any]]] = {}
    for e in results["episodes"]:
        by_task.setdefault(str(e["task"]), []).append(e)
    for task, episodes in by_task.items():
        failures: dict[str, int] = {}
        for e in episodes:
            for f in e["executor_failures"]:
                failures[f["kind"]] = failures.get(f["kind"], 0) + 1
        kpe = [int(e["keyframes"]) for e in episodes]
        results["tasks"][task].update({
            "keyframes_per_episode": kpe,
            "mean_keyframes": float(np.mean(kpe)),
            "executor_failures": failures,
            "aborted": [e["abort_reason"] for e in episodes],
        })
    return results


def format_keyframe_table(results: dict[str, Any]) -> str:
    """Plain-text table: task, successes, rate, 95% CI, keyframes per episode, executor failures."""
    lines = [f"{'task':<24} {'success':>9} {'rate':>6}   {'95% CI':<10} {'kf/ep':>5}  executor failures", "-" * 72]
    for task, r in results["tasks"].items():
        fails = ", ".join(f"{k} {v}" for k, v in sorted(r["executor_failures"].items())) or "-"
        lines.append(f"{task:<24} {r['successes']:>4}/{r['trials']:<4} {100 * r['rate']:>5.0f}%  "
                     f"[{100 * r['ci_low']:.0f}, {100 * r['ci_high']:.0f}]{'':<3} {r['mean_keyframes']:>5.1f}  {fails}")
    o = results["overall"]
    lines.append("-" * 72)
    lines.append(f"{'mean':<24} {o['successes']:>4}/{o['trials']:<4} {100 * results['mean_success']:>5.0f}%  "
                 f"[{100 * o['ci_low']:.0f}, {100 * o['ci_high']:.0f}]")
    return "\n".join(lines)
