"""What the demo's point cloud holds of each scene object: points per frame on the puck, the goal, the gripper.

Scripted-expert episodes of the puck tasks (pick-place, push) are rendered with the demo's cameras;
every frame also gets a MuJoCo segmentation image per camera
(:meth:`pointact.envs.metaworld.MetaWorldEnv.object_labels`: manipulated object, goal marker,
gripper, table, other). The cloud is made by the processor's own code, the ``metaworld_demo`` recipe
(stored millimetre depth, :func:`pointact.geometry.make_point_cloud`), with
``return_source=True``: each point's source pixel, so the pixel labels follow the points through
the crop, the voxels and the sampling (:func:`pointact.geometry.pointcloud.point_labels`). The
first frame of every task is checked point for point against :class:`pointact.data.processor.Preprocessor`
(the inference chain).

Reported per task and cloud recipe (the demo's, and each ``--variant``): mean points per frame on
each object in the sampled cloud (and before the sampling), the share of frames with fewer than
``--few`` object points, the object pixels the cameras see and how many of those the crop keeps.
With ``--step-time`` also the training-step time of experiments (interleaved, real batches of
small stores recorded with each one's cameras). With ``--checkpoint`` also each object's share of the input-gradient saliency
(:func:`pointact.viz.probe.point_saliency`, the definition of ``pointact probe``) on the same frames.
With ``--sensor-noise LEVEL [--pose-error CM,DEG]`` every frame first goes through the depth-sensor
model (:func:`pointact.geometry.sensor.apply_sensor_noise`, a fixed generator per frame, the same
noisy frames for every recipe; the pose error Gaussian per axis, as the
``metaworld_demo_sensor_noise`` training augmentation draws it); the labels stay those of the clean
pixels (a lateral-noise pixel may read a neighbour's depth).

    python benchmarks/cloud_objects.py [--tasks pick-place,push] [--episodes 3] \\
        [--variant 'corner=cameras:("corner","corner4")'] [--variant 'topview=cameras:("corner4","topview");robot_mask:None'] \\
        [--checkpoint [NAME=]CKPT] [--sensor-noise 1 --pose-error 1,1] [--json out.json]
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import logging
import time
from typing import Any

import numpy as np

from pointact.cpu import cpu_model
from pointact.data.transforms import StoredDepth
from pointact.envs.metaworld import OBJECT_LABELS, TRAIN_SEED_BASE, MetaWorldEnv
from pointact.envs.metaworld.collect import record_expert_episode
from pointact.eval.demo import demo_env_config
from pointact.geometry import PointCloudConfig, backproject_depth, make_point_cloud
from pointact.geometry.pointcloud import cloud_cameras, crop_to_box, point_labels, voxelized_points

logger = logging.getLogger(__name__)
COUNTED = ("object", "goal", "gripper", "table", "other")


def demo_cloud_config() -> PointCloudConfig:
    """The ``metaworld_demo`` recipe's cloud (what the demo's policy sees), its cameras named: the
    demo's recordings' (``cameras=None`` reads them all, sorted), so more can be rendered here."""
    from pointact.train.experiments import metaworld_demo

    cfg = metaworld_demo().policy.point_cloud
    return cfg if cfg.cameras is not None else dataclasses.replace(cfg, cameras=tuple(sorted(demo_env_config().cameras)))


def parse_variant(text: str, base: PointCloudConfig) -> tuple[str, PointCloudConfig]:
    """``NAME=field:value;field:value`` (Python literals) -> ``(NAME, base with those fields replaced)``;
    ``NAME=recipe:EXPERIMENT[;field:value...]`` -> that training experiment's cloud (with those fields replaced)."""
    name, _, spec = text.partition("=")
    if not name or not spec:
        raise SystemExit(f"--variant {text!r}: write NAME=field:value[;field:value], e.g. fps=sampling:'fps'")
    items = spec.split(";")
    if items[0].startswith("recipe:"):
        from pointact.train.experiments import get_config

        base = get_config(items.pop(0)[len("recipe:"):].strip()).policy.point_cloud
    changes: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition(":")
        try:
            changes[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError) as err:
            raise SystemExit(f"--variant {text!r}: {value!r} is not a Python literal") from err
    return name, dataclasses.replace(base, **changes)


def noisy_frames(frames: list[tuple[dict, dict[str, np.ndarray]]], level: float, pose_cm: float, pose_deg: float
                 ) -> list[tuple[dict, dict[str, np.ndarray]]]:
    """``frames`` with every observation through the sensor model of ``level`` and a Gaussian camera-pose
    error of ``pose_cm`` / ``pose_deg`` (std per axis), frame ``i`` drawn with ``default_rng(i)``."""
    from pointact.geometry.sensor import SensorNoiseConfig, apply_sensor_noise

    cfg = SensorNoiseConfig.level(level, extrinsic_cm=pose_cm, extrinsic_deg=pose_deg, extrinsic_mode="gaussian")
    return [(apply_sensor_noise(obs, cfg, np.random.default_rng(i)), labels) for i, (obs, labels) in enumerate(frames)]


def record_frames(task: str, episodes: int, every: int,
                  cameras: tuple[str, ...]) -> list[tuple[dict, dict[str, np.ndarray]]]:
    """``(observation with stored depth, {camera: object-label image})`` of every ``every``-th expert frame,
    rendered from ``cameras`` (a recipe's ``cameras`` picks its cloud's among them)."""
    env = MetaWorldEnv(dataclasses.replace(demo_env_config(), task=task, cameras=tuple(cameras)))
    frames: list[tuple[dict, dict[str, np.ndarray]]] = []
    stored = StoredDepth("mm")  # the store keeps depth in millimetres; training and inference read that
    step = [0]

    def keep(env_: MetaWorldEnv, obs: dict) -> None:
        if step[0] % every == 0:
            frames.append((stored(dict(obs)), {c: env_.object_labels(c) for c in env_.cfg.cameras}))
        step[0] += 1

    try:
        for k in range(episodes):
            step[0] = 0
            record_expert_episode(env, TRAIN_SEED_BASE + k, on_frame=keep)
    finally:
        env.close()
    return frames


def check_against_processor(obs: dict, cfg: PointCloudConfig) -> None:
    """Raise if ``make_point_cloud`` and the processor's inference chain disagree on ``obs``."""
    from pointact.data.processor import Preprocessor, build_processor
    from pointact.data.store import StoreMetadata
    from pointact.train.experiments import metaworld_demo

    demo = metaworld_demo()
    policy = dataclasses.replace(demo.policy, point_cloud=cfg)
    cams = list(obs["depths"])
    meta = StoreMetadata(env="metaworld", cameras=cams, has_depth=cams, depth_unit="mm", state_dim=4, action_dim=4,
                         image_hw={c: list(np.shape(obs["depths"][c])) for c in cams})
    processor = build_processor(policy, dataclasses.replace(demo.data, root=""), meta)
    coord = Preprocessor(processor).sample(obs)["coord"]
    mine = make_point_cloud(obs, cfg)[0]
    if coord.shape != mine.shape or not np.array_equal(coord, mine):
        raise RuntimeError("make_point_cloud differs from the processor's cloud: this benchmark no longer measures "
                           "what the policy sees")


def count_objects(frames: list[tuple[dict, dict[str, np.ndarray]]], cfg: PointCloudConfig) -> dict[str, Any]:
    """Per-object point counts per frame (sampled cloud, voxelized cloud, seen pixels, pixels in the crop)."""
    codes = {n: OBJECT_LABELS.index(n) for n in COUNTED}
    sampled = {n: [] for n in COUNTED}
    voxels = {n: [] for n in COUNTED}
    pixels, in_crop = [], []
    t0 = time.perf_counter()
    for obs, labels in frames:
        _, _, source = make_point_cloud(obs, cfg, return_source=True)
        lab = point_labels(source, labels, obs, cfg)
        for n, c in codes.items():
            sampled[n].append(int((lab == c).sum()))
        _, vsource = voxelized_points(obs, cfg, return_source=True)
        vlab = point_labels(vsource, labels, obs, cfg)
        for n, c in codes.items():
            voxels[n].append(int((vlab == c).sum()))
        # the object's valid pixels, and how many of them the crop keeps
        seen = kept = 0
        for cam in cloud_cameras(obs, cfg):
            d = np.asarray(obs["depths"][cam])
            m = (labels[cam] == codes["object"]) & (d > 0)
            seen += int(m.sum())
            if m.any() and cfg.workspace_min is not None:  # back-project the object's pixels only
                pts, _ = backproject_depth(np.where(m, d, 0.0), obs["K_cam"][cam], obs["T_world_cam"][cam])
                kept += int(crop_to_box(pts, cfg.workspace_min, cfg.workspace_max).sum())
            else:
                kept += int(m.sum())
        pixels.append(seen)
        in_crop.append(kept)
    ms = 1e3 * (time.perf_counter() - t0) / max(1, len(frames))
    total = np.sum([sampled[n] for n in COUNTED], axis=0)
    return {"frames": len(frames), "points": float(np.mean(total)),
            "sampled": {n: float(np.mean(v)) for n, v in sampled.items()},
            "voxelized": {n: float(np.mean(v)) for n, v in voxels.items()},
            "object_min": int(np.min(sampled["object"])),
            "object_per_frame": sampled["object"],
            "object_pixels": float(np.mean(pixels)), "object_pixels_in_crop": float(np.mean(in_crop)),
            "ms_per_frame_with_labels": ms}


def camera_visibility(frames: list[tuple[dict, dict[str, np.ndarray]]]) -> dict[str, dict[str, float]]:
    """Per rendered camera: mean object / goal pixels per frame and the share of frames without an object pixel."""
    obj, goal = OBJECT_LABELS.index("object"), OBJECT_LABELS.index("goal")
    out = {}
    for cam in frames[0][1]:
        px = np.array([(labels[cam] == obj).sum() for _, labels in frames])
        out[cam] = {"object_pixels": float(px.mean()), "frames_without_object": float(np.mean(px == 0)),
                    "goal_pixels": float(np.mean([(labels[cam] == goal).sum() for _, labels in frames]))}
    return out


def saliency_shares(checkpoint: str, frames: list[tuple[dict, dict[str, np.ndarray]]],
                    cameras: tuple[str, ...] | None = None, batch_size: int = 8) -> dict[str, float]:
    """Each object's mean share of the input-gradient saliency of ``checkpoint``'s predicted chunk.

    ``cameras``: the depth cameras its cloud was trained on; the frames' other depth images are dropped
    first, so a checkpoint whose cloud reads every depth camera (``cameras=None``) sees only its own."""
    from pointact.data import collate_samples
    from pointact.viz.probe import point_saliency
    from pointact.viz.rerun_viewer import policy_inputs

    inputs = policy_inputs(checkpoint)
    cfg = inputs.point_cloud
    codes = {n: OBJECT_LABELS.index(n) for n in COUNTED}
    shares: dict[str, list[float]] = {n: [] for n in COUNTED}
    for b0 in range(0, len(frames), batch_size):
        chunk = frames[b0 : b0 + batch_size]
        samples, labs = [], []
        for obs, labels in chunk:
            if cameras is not None:
                obs = {**obs, "depths": {c: obs["depths"][c] for c in cameras}}
            sample = inputs.transforms(dict(obs), None)
            coord, _, source = make_point_cloud(obs, cfg, return_source=True)
            if not np.array_equal(coord, sample["coord"]):
                raise RuntimeError("the checkpoint's chain and make_point_cloud disagree; saliency labels would be wrong")
            samples.append(sample)
            labs.append(point_labels(source, labels, obs, cfg))
        batch = collate_samples(samples)
        sal = point_saliency(inputs.policy, batch)
        offsets = np.concatenate([[0], batch["offset"].numpy()])
        for i, lab in enumerate(labs):
            s = sal[offsets[i] : offsets[i + 1]]
            for n, c in codes.items():
                shares[n].append(float(s[lab == c].sum() / max(s.sum(), 1e-12)))
    return {n: float(np.mean(v)) for n, v in shares.items()}


def step_times(experiments: list[str], tasks: list[str], rounds: int = 12) -> dict[str, dict[str, float]]:
    """Training-step time of each experiment on real batches of its own small store (3 expert episodes per
    task, recorded with the cameras it reads), alternating between the experiments ``rounds`` times
    after a warm-up (one process, so the ratio holds on a shared machine)."""
    import shutil
    import statistics
    import tempfile
    from pathlib import Path

    import torch

    from pointact.eval.demo import demo_train_config, recording_cameras, stage_collect
    from train_step import demo_store_case, make_step  # benchmarks/ is on the path of a benchmark script

    root = Path(tempfile.mkdtemp(prefix="cloud-objects-step-"))
    steps, info = {}, {}
    for exp in experiments:
        out = root / exp
        stage_collect(out, tasks, 3, 1, False, False, cameras=recording_cameras(demo_train_config(out, out, exp)))
        policy, batches, optim, threads, info[exp] = demo_store_case(out / "episodes", out / "vlm_cache", 8, exp)
        torch.set_num_threads(threads)
        steps[exp] = make_step(policy, batches, optim)
        for _ in range(3):
            steps[exp]()
    times: dict[str, list[float]] = {e: [] for e in experiments}
    for _ in range(rounds):
        for exp, step in steps.items():
            t = time.perf_counter()
            step()
            times[exp].append(time.perf_counter() - t)
    shutil.rmtree(root, ignore_errors=True)
    return {e: {"min_s": min(v), "median_s": statistics.median(v), "points_per_batch": info[e]["points"],
                "threads": info[e]["threads"]} for e, v in times.items()}


def format_table(results: dict[str, dict[str, Any]], few: int) -> str:
    head = (f"{'task':<11} {'cloud':<14} {'points':>6} " + " ".join(f"{n:>8}" for n in COUNTED)
            + f"  {'obj<' + str(few):>6} {'obj min':>7} {'obj px':>7} {'in crop':>7}  {'before sampling (obj)':>22}")
    lines = [head, "-" * len(head)]
    for key, r in results.items():
        task, variant = key.split("|")
        few_share = 100 * np.mean(np.asarray(r["object_per_frame"]) < few)
        lines.append(f"{task:<11} {variant:<14} {r['points']:>6.0f} "
                     + " ".join(f"{r['sampled'][n]:>8.1f}" for n in COUNTED)
                     + f"  {few_share:>5.0f}% {r['object_min']:>7d} {r['object_pixels']:>7.1f} "
                       f"{r['object_pixels_in_crop']:>7.1f}  {r['voxelized']['object']:>22.1f}")
        if "saliency" in r:
            lines.append(f"{'':<11} {'  saliency %':<14} {'':>6} "
                         + " ".join(f"{100 * r['saliency'][n]:>8.1f}" for n in COUNTED))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default="pick-place,push", help="comma-separated Meta-World tasks")
    parser.add_argument("--episodes", type=int, default=3, help="expert episodes per task (training seeds 0..)")
    parser.add_argument("--every", type=int, default=1, help="keep every n-th frame")
    parser.add_argument("--record-cameras", default="corner4,topview,corner",
                        help="cameras rendered (the recipes' cloud cameras are picked among them)")
    parser.add_argument("--few", type=int, default=5, help="report the share of frames with fewer object points")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=field:value[;field:value]",
                        help="another cloud recipe: the demo's with these PointCloudConfig fields replaced")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="[NAME=]CKPT",
                        help="also the saliency share per object of this checkpoint (NAME: the variant it reads)")
    parser.add_argument("--step-time", default=None, metavar="EXP,EXP",
                        help="also time the training step of these experiments on their own small stores")
    parser.add_argument("--sensor-noise", type=float, default=0.0, metavar="LEVEL",
                        help="pass every frame through the depth-sensor model of this level first (0 = off)")
    parser.add_argument("--pose-error", default="0,0", metavar="CM,DEG",
                        help="with --sensor-noise: Gaussian camera-pose error per axis (std), e.g. 1,1")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    base = demo_cloud_config()
    variants = {"demo": base, **dict(parse_variant(v, base) for v in args.variant)}
    ckpts = dict((c.split("=", 1) if "=" in c else ("demo", c)) for c in args.checkpoint)
    results: dict[str, dict[str, Any]] = {}
    visibility: dict[str, dict[str, dict[str, float]]] = {}
    t0 = time.perf_counter()
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        frames = record_frames(task, args.episodes, args.every, tuple(args.record_cameras.split(",")))
        logger.info("%s: %d frames of %d expert episodes", task, len(frames), args.episodes)
        clean = frames[0][0]  # the processor check runs on a clean frame (its chain rounds depth to mm)
        if args.sensor_noise > 0 or args.pose_error != "0,0":
            cm, deg = (float(v) for v in args.pose_error.split(","))
            frames = noisy_frames(frames, args.sensor_noise, cm, deg)
        visibility[task] = camera_visibility(frames)
        for name, cfg in variants.items():
            check_against_processor(clean, cfg)
            r = count_objects(frames, cfg)
            if name in ckpts:
                r["saliency"] = saliency_shares(ckpts[name], frames, cloud_cameras(frames[0][0], cfg))
            r["config"] = cfg.to_dict()
            results[f"{task}|{name}"] = r
    print("camera      " + " ".join(f"{t:>34}" for t in visibility))
    print("            " + " ".join(f"{'object px  frames w/o obj  goal px':>34}" for _ in visibility))
    for cam in next(iter(visibility.values())):
        print(f"{cam:<12}" + " ".join(f"{v[cam]['object_pixels']:>9.1f} {100 * v[cam]['frames_without_object']:>15.0f}% "
                                      f"{v[cam]['goal_pixels']:>7.1f}" for v in visibility.values()))
    print(format_table(results, args.few))
    steps = {}
    if args.step_time:
        tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
        steps = step_times([e.strip() for e in args.step_time.split(",")], tasks)
        first = next(iter(steps.values()))["median_s"]
        for exp, r in steps.items():
            print(f"training step {exp:<26} {r['points_per_batch']:>5} points per batch of 16, {r['threads']} thread(s): "
                  f"min {r['min_s']:.3f} s, median {r['median_s']:.3f} s ({r['median_s'] / first:.2f}x)")
    print(f"{time.perf_counter() - t0:.0f} s on {cpu_model()}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"results": results, "cameras": visibility, "step_times": steps, "cpu": cpu_model(), "episodes": args.episodes, "every": args.every,
                       "sensor_noise": args.sensor_noise, "pose_error": args.pose_error}, f,
                      indent=2)


if __name__ == "__main__":
    main()
