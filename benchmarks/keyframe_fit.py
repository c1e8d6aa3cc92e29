"""How closely a keyframe-head checkpoint fits the keyposes of its own training frames.

A keyframe policy's predicted pose is executed open-loop (``pointact.envs.executor``), so its
absolute error is what the executor must absorb: the regression head re-plans every chunk and
corrects a miss, the keyframe head does not. This reads the run's ``train_config.json``, builds its
dataset with augmentation off (every sample exactly what evaluation would build from that frame),
predicts the next keypose on a random subset of the training frames and compares it with the label:

- position error (millimetres) overall, per axis and in x-y; the predicted gripper state against
  the label's;
- the grasps: frames whose target closes the gripper while the hand is still open (the frame's own
  ``keyframe_target`` row says open), where the fingers must land beside the object.

    python benchmarks/keyframe_fit.py outputs/demo_libero_object_keyframe/train --frames 240 --out fit.json

CPU only; one torch thread (it is meant to run beside a training).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _quantiles_mm(x: np.ndarray) -> dict[str, float]:
    if len(x) == 0:
        return {}
    return {q: round(float(np.percentile(x, p)) * 1e3, 1) for q, p in (("p25", 25), ("median", 50), ("p75", 75), ("p90", 90))}


def main() -> None:
    import torch

    from pointact.config_io import load_json
    from pointact.cpu import describe_cpu
    from pointact.data.datasets import collate_samples, make_dataset
    from pointact.data.inference import InferencePolicy
    from pointact.train.config import TrainConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a training run directory (train_config.json, checkpoints/)")
    ap.add_argument("--checkpoint", default="last", help="the checkpoint under RUN/checkpoints (default: last)")
    ap.add_argument("--frames", type=int, default=240, help="training frames drawn at random (0 = all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = ap.parse_args()

    torch.set_num_threads(1)
    cfg = load_json(TrainConfig, args.run / "train_config.json")
    if cfg.data.keyframes_from is None:
        raise SystemExit(f"{args.run} trains a chunk head (data.keyframes_from is unset): this measures keyframe heads")
    model = InferencePolicy.from_checkpoint(args.run / "checkpoints" / args.checkpoint)
    ds = make_dataset(cfg.data, train=False, policy_config=model.policy.config)
    n = len(ds) if args.frames <= 0 else min(args.frames, len(ds))
    picks = np.sort(np.random.default_rng(args.seed).choice(len(ds), size=n, replace=False))
    own = ds.store.lowdim(cfg.data.keyframe_target)  # per frame: the hand's own keypose row (xyz, euler, open)

    start = time.perf_counter()
    pred, label = [], []
    for i in range(0, n, args.batch):
        samples = [ds[int(j)] for j in picks[i:i + args.batch]]
        pred.append(model.predict_batch(collate_samples(samples))[:, 0])
        label.append(np.stack([s["action"][0] for s in samples]))
    pred, label = np.concatenate(pred), np.concatenate(label)
    seconds = time.perf_counter() - start

    d = pred[:, :3] - label[:, :3]
    err = np.linalg.norm(d, axis=1)
    open_pred, open_label = pred[:, 6] > 0.5, label[:, 6] > 0.5
    hand_open = own[ds.frames[picks], 6] > 0.5
    grasp = ~open_label & hand_open
    result = {
        "run": str(args.run), "checkpoint": args.checkpoint, "frames": int(n), "dataset_frames": len(ds),
        "position_error_mm": _quantiles_mm(err),
        "axis_abs_error_median_mm": [round(float(x) * 1e3, 1) for x in np.median(np.abs(d), axis=0)],
        "xy_error_mm": _quantiles_mm(np.linalg.norm(d[:, :2], axis=1)),
        "gripper_accuracy": round(float((open_pred == open_label).mean()), 3),
        "grasps": int(grasp.sum()),
        "grasp_xy_error_mm": _quantiles_mm(np.linalg.norm(d[grasp, :2], axis=1)),
        "grasp_z_error_median_mm": round(float(np.median(d[grasp, 2])) * 1e3, 1) if grasp.any() else None,
        "grasps_predicted_closed": int((grasp & ~open_pred).sum()),
        "seconds": round(seconds, 1), "cpu": describe_cpu(),
    }
    print(json.dumps(result, indent=1))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
