"""``pointact bench robustness CKPT [CKPT ...]``: success against depth noise and calibration error.

Every checkpoint is evaluated on the same Meta-World tasks and seeds at each sensor-noise level
(``--levels``) and each camera-pose error (``--extrinsic CM:DEG,...``); prints a table and writes
``robustness.json`` and ``robustness.png`` (:mod:`pointact.eval.robustness`). Give a checkpoint
trained without and one trained with the sensor augmentation (``metaworld_demo`` and
``metaworld_demo_sensor_noise``) to see what the augmentation buys.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

logger = logging.getLogger(__name__)


def _floats(text: str) -> list[float]:
    return [float(t) for t in text.split(",") if t.strip()]


def _errors(text: str) -> list[tuple[float, float]]:
    out = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        cm, sep, deg = item.partition(":")
        if not sep:
            raise argparse.ArgumentTypeError(f"--extrinsic items are CM:DEG (e.g. 2:2), got {item!r}")
        out.append((float(cm), float(deg)))
    return out


def add_robustness_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("robustness")
    g.add_argument("--labels", default=None, help="comma-separated curve names, one per checkpoint")
    g.add_argument("--levels", type=_floats, default=[0.0, 0.5, 1.0, 2.0, 4.0],
                   help="sensor-noise levels (SensorNoiseConfig.level; 1 = RealSense-class)")
    g.add_argument("--extrinsic", type=_errors, default=[(0.0, 0.0), (1.0, 1.0), (2.0, 2.0), (3.0, 3.0), (5.0, 5.0)],
                   help="camera-pose errors CM:DEG, comma-separated (every camera, random direction per episode)")
    g.add_argument("--batch-envs", type=int, default=10, help="simulators run in lockstep")
    g.add_argument("--device", default="cpu")


def run_robustness(args: argparse.Namespace) -> int:
    from pointact.eval.robustness import RobustnessConfig, robustness_sweep

    if not args.checkpoints:
        logger.error("bench robustness needs checkpoint directories: pointact bench robustness CKPT [CKPT ...]")
        return 2
    labels = [t.strip() for t in args.labels.split(",")] if args.labels else [Path(c).resolve().parent.parent.name
                                                                             or Path(c).name for c in args.checkpoints]
    if len(labels) != len(args.checkpoints) or len(set(labels)) != len(labels):
        logger.error("--labels must give one distinct name per checkpoint, got %s for %d checkpoints", labels,
                     len(args.checkpoints))
        return 2
    cfg = RobustnessConfig(tasks=tuple(args.tasks), episodes_per_task=args.eval_episodes,
                           noise_levels=tuple(args.levels), extrinsic_errors=tuple(args.extrinsic),
                           max_episode_steps=args.eval_max_steps, batch_envs=args.batch_envs)
    res = robustness_sweep(dict(zip(labels, args.checkpoints)), cfg, args.out or "outputs/bench_robustness",
                           progress=not args.no_progress, device=args.device, force=args.force)
    lines = []
    for label, c in res["curves"].items():
        lines.append(f"{label}  ({c['checkpoint']})")
        lines.append("  noise level  " + "  ".join(f"{p['level']:>5g}" for p in c["noise"]))
        lines.append("  success %    " + "  ".join(f"{100 * p['rate']:>5.0f}" for p in c["noise"]))
        lines.append("  pose error   " + "  ".join(f"{p['cm']:g}cm{p['deg']:g}°".rjust(7) for p in c["extrinsic"]))
        lines.append("  success %    " + "  ".join(f"{100 * p['rate']:>7.0f}" for p in c["extrinsic"]))
    lines.append(f"chart: {res['chart']}   ({res['wall_s'] / 60:.1f} min)")
    print("\n".join(lines))  # noqa: T201 - CLI output
    return 0
