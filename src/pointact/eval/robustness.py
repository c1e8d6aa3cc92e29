"""Robustness curves: Meta-World success against depth-noise level and against camera-pose error.

For each checkpoint the same evaluation (tasks, seeds, episodes) is repeated with the simulator's
depth passed through the sensor model of :mod:`pointact.geometry.sensor`:

- noise sweep: :meth:`SensorNoiseConfig.level` ``k`` (``k = 1``: a RealSense-class camera at
  table-top range; axial noise, lateral noise, flying pixels, holes, dropout), no pose error;
- extrinsic sweep: perfect depth, every camera's pose off by exactly ``cm`` centimetres and
  ``deg`` degrees in a random direction, drawn once per episode and camera (a wrong calibration).

The policy sees the perturbed depth and pose through its own inference chain (the checkpoint's
point-cloud recipe), exactly as it would see a real camera. Results: ``robustness.json`` and
``robustness.png`` (two panels, success with 95% Wilson intervals, one line per checkpoint).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pointact.envs.metaworld import EVAL_SEED_BASE, canonical_task_name

logger = logging.getLogger(__name__)

__all__ = ["RobustnessConfig", "robustness_sweep", "save_robustness_chart"]


@dataclass
class RobustnessConfig:
    """What :func:`robustness_sweep` evaluates.

    Attributes:
        tasks: Meta-World tasks; episodes_per_task: rollouts per task and setting.
        noise_levels: sensor-noise levels (0 = perfect depth).
        extrinsic_errors: ``(cm, deg)`` camera-pose errors ((0, 0) reuses the level-0 result).
        max_episode_steps: step limit (``None``: the checkpoint's env setting).
        seed: first evaluation seed (the same seeds for every setting).
        batch_envs: simulators in lockstep.
    """

    tasks: tuple[str, ...]
    episodes_per_task: int = 10
    noise_levels: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0)
    extrinsic_errors: tuple[tuple[float, float], ...] = ((0.0, 0.0), (1.0, 1.0), (2.0, 2.0), (3.0, 3.0), (5.0, 5.0))
    max_episode_steps: int | None = None
    seed: int = EVAL_SEED_BASE
    batch_envs: int = 10

    def __post_init__(self) -> None:
        self.tasks = tuple(canonical_task_name(t) for t in ((self.tasks,) if isinstance(self.tasks, str) else self.tasks))
        self.noise_levels = tuple(float(v) for v in self.noise_levels)
        self.extrinsic_errors = tuple((float(a), float(b)) for a, b in self.extrinsic_errors)
        if not self.tasks or self.episodes_per_task < 1:
            raise ValueError(f"need at least one task and episodes_per_task >= 1, got {self.tasks} and "
                             f"{self.episodes_per_task}")
        if any(v < 0 for v in self.noise_levels) or any(a < 0 or b < 0 for a, b in self.extrinsic_errors):
            raise ValueError(f"noise levels and extrinsic errors must be >= 0, got {self.noise_levels} and "
                             f"{self.extrinsic_errors}")
        if not self.noise_levels and not self.extrinsic_errors:
            raise ValueError("give at least one noise level or extrinsic error")


def _point(results: dict[str, Any], **key: float) -> dict[str, Any]:
    o = results["overall"]
    return {**key, "rate": results["mean_success"], "ci_low": o["ci_low"], "ci_high": o["ci_high"],
            "trials": o["trials"], "successes": o["successes"], "tasks": {t: r["rate"] for t, r in results["tasks"].items()}}


def _reusable(path: Path, ckpt: str | Path, env: Any, cfg: RobustnessConfig) -> dict[str, Any] | None:
    """The results in ``path`` if they are this setting's evaluation of the current ``ckpt`` weights, else ``None``.

    Same checkpoint directory, written after its weights, same env (sensor model included), tasks,
    episodes and first seed: the evaluation is deterministic in these, so it would give the same numbers.
    """
    if not path.is_file():
        return None
    weights = Path(ckpt) / "model.safetensors"
    if weights.exists() and path.stat().st_mtime < weights.stat().st_mtime:
        return None
    try:
        prev = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    # the blocks pointact.eval.results.build_results writes: env settings, protocol, evaluated tasks
    settings = {k: v for k, v in json.loads(json.dumps(dataclasses.asdict(env))).items() if k != "task"}
    recorded = {k: v for k, v in (prev.get("env") or {}).items() if k not in ("benchmark", "tasks")}
    protocol = prev.get("protocol") or {}
    same = (Path(str(prev.get("checkpoint", ""))).resolve() == Path(ckpt).resolve()
            and recorded == settings
            and protocol.get("episodes_per_task") == cfg.episodes_per_task and protocol.get("first_seed") == cfg.seed
            and sorted(prev.get("tasks", {})) == sorted(cfg.tasks))
    return prev if same else None


def robustness_sweep(checkpoints: Mapping[str, str | Path], cfg: RobustnessConfig, out_dir: str | Path,
                     progress: bool = True, device: str = "cpu", force: bool = False) -> dict[str, Any]:
    """Evaluate every ``checkpoints[label]`` at every setting of ``cfg``; writes JSON and chart in ``out_dir``.

    A setting whose ``out_dir/<label>/<setting>/results.json`` already holds this evaluation (see
    :func:`_reusable`) is read back, not re-run (``force``: re-run everything): an interrupted sweep
    resumes, and adding a checkpoint evaluates only that one.
    """
    from pointact.envs.metaworld import METAWORLD_PROTOCOL
    from pointact.eval import evaluate
    from pointact.eval.metaworld import load_env_config
    from pointact.geometry.sensor import SensorNoiseConfig

    out = Path(out_dir)
    t0 = time.perf_counter()
    curves: dict[str, Any] = {}
    for label, ckpt in checkpoints.items():
        base_env = load_env_config(ckpt)
        if cfg.max_episode_steps is not None:
            base_env = dataclasses.replace(base_env, max_episode_steps=cfg.max_episode_steps)
        cache: dict[tuple[float, float, float], dict[str, Any]] = {}

        def run(level: float, cm: float, deg: float, label: str = label, ckpt: str | Path = ckpt,
                base_env: Any = base_env, cache: dict = cache) -> dict[str, Any]:
            key = (level, cm, deg)
            if key not in cache:
                noise = SensorNoiseConfig.level(level, extrinsic_cm=cm, extrinsic_deg=deg)
                env = dataclasses.replace(base_env, sensor_noise=None if noise.is_off else noise)
                tag = f"noise{level:g}_ext{cm:g}cm{deg:g}deg"
                prev = None if force else _reusable(out / label / tag / "results.json", ckpt, env, cfg)
                if prev is not None:
                    logger.info("robustness %s: %s reused from %s (--force to re-run)", label, tag, out / label / tag)
                    cache[key] = prev
                    return prev
                logger.info("robustness %s: %s", label, tag)
                protocol = dataclasses.replace(
                    METAWORLD_PROTOCOL, episodes_per_task=cfg.episodes_per_task, first_seed=cfg.seed,
                    parallel_envs=min(cfg.batch_envs, cfg.episodes_per_task), videos_per_task=0,
                    max_steps=base_env.max_episode_steps)
                cache[key] = evaluate(ckpt, "metaworld", cfg.tasks, protocol, env_config=env, out_dir=out / label / tag,
                                      progress=progress, device=device)
            return cache[key]

        curves[label] = {
            "checkpoint": str(ckpt),
            "noise": [_point(run(v, 0.0, 0.0), level=v) for v in cfg.noise_levels],
            "extrinsic": [_point(run(0.0, cm, deg), cm=cm, deg=deg) for cm, deg in cfg.extrinsic_errors],
        }
    result = {"config": dataclasses.asdict(cfg), "curves": curves, "wall_s": time.perf_counter() - t0}
    out.mkdir(parents=True, exist_ok=True)
    result["chart"] = str(save_robustness_chart(curves, out / "robustness.png",
                                                title=f"Meta-World {', '.join(cfg.tasks)}: "
                                                      f"{cfg.episodes_per_task} episodes/task per point"))
    (out / "robustness.json").write_text(json.dumps(result, indent=2))
    return result


def save_robustness_chart(curves: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]], path: str | Path,
                          title: str = "") -> Path:
    """Two panels: success (%) vs sensor-noise level and vs camera-pose error (cm / deg), 95% CIs."""
    import numpy as np

    from pointact.eval.plots import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for label, c in curves.items():
        for ax, key in zip(axes, ("noise", "extrinsic")):
            pts = c.get(key) or []
            if not pts:
                continue
            x = np.arange(len(pts)) if key == "extrinsic" else np.array([p["level"] for p in pts])
            rate = np.array([p["rate"] for p in pts])
            err = np.array([[p["rate"] - p["ci_low"] for p in pts], [p["ci_high"] - p["rate"] for p in pts]])
            ax.errorbar(x, 100 * rate, yerr=100 * err, marker="o", capsize=3, label=label)
            if key == "extrinsic":
                ax.set_xticks(x)
                ax.set_xticklabels([f"{p['cm']:g} cm\n{p['deg']:g}°" for p in pts], fontsize=8)
    axes[0].set_xlabel("depth-noise level (1 = RealSense-class camera)")
    axes[1].set_xlabel("camera-pose error (every camera, random direction)")
    for ax in axes:
        ax.set_ylim(-2, 102)
        ax.set_ylabel("success rate (%)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title or "success against sensor noise and calibration error (95% Wilson CI)", fontsize=10)
    return save_figure(fig, path)
