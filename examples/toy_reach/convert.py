"""A dataset format added from outside pointact (docs/extending.md): this robot's own recordings
converted into an episode store, which ``pointact inspect`` and ``pointact train`` then read.

The toy robot logs one ``episode_<k>.npz`` per episode (its own conventions, standing in for a
real robot's logs): ``rgb (T, H, W, 3)`` uint8, ``depth_mm (T, H, W)`` uint16 millimetres,
``hand_xyz (T, 3)`` metres, ``action (T, 3)`` in [-1, 1], and scalars ``task``, ``instruction``,
``seed``, ``success``; the camera's calibration is one ``calibration.json`` next to them
(``K`` 3x3 pixels, ``T_world_cam`` 4x4 OpenCV camera -> world, metres). :func:`convert` turns
each frame into the raw observation dict and writes it with ``EpisodeWriter``, which checks every
frame against the store (missing camera keys, shapes, dtypes) and commits episode by episode.

    python -m toy_reach.convert record outputs/toy/recordings --episodes 4   # the scripted expert
    python -m toy_reach.convert convert outputs/toy/recordings outputs/toy/store
    pointact inspect outputs/toy/store
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from pointact.data.store import EpisodeWriter, StoreMetadata

from .env import CAMERA, IMAGE_SIZE, INSTRUCTIONS, ToyReachEnv, scripted_action

CALIBRATION = "calibration.json"


def record(out_dir: str | Path, tasks=tuple(INSTRUCTIONS), episodes: int = 2, first_seed: int = 100,
           max_steps: int = 20) -> list[Path]:
    """Run the scripted expert and log ``episodes`` per task in the robot's own format; returns the files.

    Seeds as ``pointact eval`` numbers them, from ``first_seed`` (default clear of the evaluation's 0, 1, ...).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for t, task in enumerate(tasks):
        env = ToyReachEnv(task, limit=max_steps)
        for k in range(episodes):
            seed = first_seed + 10_000 * t + k
            obs, _ = env.reset(seed)
            log: dict[str, list] = {"rgb": [], "depth_mm": [], "hand_xyz": [], "action": []}
            success = done = False
            while not done:
                action = scripted_action(env)
                log["rgb"].append(obs["images"][CAMERA])
                log["depth_mm"].append(np.round(obs["depths"][CAMERA] * 1000).astype(np.uint16))
                log["hand_xyz"].append(obs["state"])
                log["action"].append(action)
                obs, _, success, truncated, _ = env.step(action)
                done = success or truncated
            path = out / f"episode_{len(files):04d}.npz"
            np.savez(path, **{k: np.stack(v) for k, v in log.items()}, task=task, instruction=env.instruction,
                     seed=seed, success=success)
            files.append(path)
        calibration = {"K": env.K.tolist(), "T_world_cam": env.T.tolist()}
    (out / CALIBRATION).write_text(json.dumps(calibration))
    return files


def convert(recordings: str | Path, store: str | Path) -> int:
    """Write every ``episode_*.npz`` of ``recordings`` into the episode store ``store``; returns the count."""
    recordings = Path(recordings)
    files = sorted(recordings.glob("episode_*.npz"))
    if not files:
        raise FileNotFoundError(f"no episode_*.npz recordings in {recordings}")
    calibration = json.loads((recordings / CALIBRATION).read_text())
    K = np.asarray(calibration["K"], np.float32)
    T = np.asarray(calibration["T_world_cam"], np.float32)
    metadata = StoreMetadata(
        fps=10.0, env="toy-reach", cameras=[CAMERA], image_hw={CAMERA: [IMAGE_SIZE, IMAGE_SIZE]},
        has_depth=[CAMERA], depth_unit="mm",  # the robot's millimetres, kept as uint16 on disk
        state_dim=3, action_dim=3, state_space="hand xyz (m)", action_space="hand xyz velocity, 1 = 2 cm/step",
    )
    with EpisodeWriter(store, metadata) as writer:
        for path in files:
            ep = np.load(path)
            writer.begin_episode(str(ep["instruction"]), task=str(ep["task"]), seed=int(ep["seed"]),
                                 info={"source": path.name})
            for rgb, depth_mm, hand, action in zip(ep["rgb"], ep["depth_mm"], ep["hand_xyz"], ep["action"]):
                obs = {  # the raw observation dict (docs/architecture.md), metres everywhere
                    "images": {CAMERA: rgb},
                    "depths": {CAMERA: depth_mm.astype(np.float32) / 1000.0},
                    "K_cam": {CAMERA: K},
                    "T_world_cam": {CAMERA: T},
                    "state": hand.astype(np.float32),
                    "instruction": str(ep["instruction"]),
                }
                writer.add_frame(obs, action)
            writer.end_episode(success=bool(ep["success"]))
        return writer.num_episodes


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m toy_reach.convert", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="log scripted-expert episodes in the robot's own format")
    rec.add_argument("recordings")
    rec.add_argument("--episodes", type=int, default=2, help="per task")
    conv = sub.add_parser("convert", help="recordings -> episode store")
    conv.add_argument("recordings")
    conv.add_argument("store")
    args = parser.parse_args(argv)
    if args.command == "record":
        print(f"{len(record(args.recordings, episodes=args.episodes))} episodes in {args.recordings}")  # noqa: T201
    else:
        print(f"{convert(args.recordings, args.store)} episodes in {args.store}")  # noqa: T201


if __name__ == "__main__":
    main()
