"""Run with the python of ``.venv-lerobot``: LeRobot's own ``LeRobotDataset.create / add_frame / save_episode /
finalize`` write a dataset.

Usage: ``write_dataset.py ROOT OUT.npz``. Three episodes of lengths 4, 3, 5 at 10 fps, two tasks, with a
1-D ``observation.state (6,)``, an n-D ``action (2, 3)``, scalars ``next.reward`` (float32) and
``next.success`` (bool), a ``video`` camera ``observation.images.front`` (LeRobot's default encoder: AV1)
and an ``image`` camera ``observation.images.wrist`` (PNG in parquet), 24x32. Writes every frame it gave
LeRobot (``state``, ``action``, ``front``, ``wrist``, ``task``, ``success``) to ``OUT.npz``.
"""

import sys

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

H, W, LENGTHS, TASKS = 24, 32, (4, 3, 5), ("pick the red cube", "open the drawer")


def frame_image(e: int, t: int, channel_shift: int) -> np.ndarray:
    """A smooth picture (gradients and a moving square), so the lossy video stays close to it."""
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([(x * 7 + 20 * t) % 256, (y * 9 + 30 * e) % 256, np.full((H, W), 60 + channel_shift)], -1)
    img[4 + t : 10 + t, 6 + 2 * e : 12 + 2 * e] = 230
    return img.astype(np.uint8)


def main():
    root, out = sys.argv[1], sys.argv[2]
    features = {
        "observation.state": {"dtype": "float32", "shape": (6,), "names": [f"joint_{i}.pos" for i in range(6)]},
        "action": {"dtype": "float32", "shape": (2, 3), "names": ["arm", "xyz"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "observation.images.front": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create("local/written", fps=10, features=features, root=root, robot_type="so101_follower",
                               use_videos=True)
    rng = np.random.default_rng(0)
    given: dict[str, list] = {k: [] for k in ("state", "action", "front", "wrist", "task", "success")}
    for e, n in enumerate(LENGTHS):
        task = TASKS[e % 2]
        for t in range(n):
            frame = {
                "observation.state": rng.normal(size=6).astype(np.float32),
                "action": rng.normal(size=(2, 3)).astype(np.float32),
                "next.reward": np.array([t / n], np.float32),
                "next.success": np.array([t == n - 1 and e != 1]),
                "observation.images.front": frame_image(e, t, 0),
                "observation.images.wrist": frame_image(e, t, 100),
                "task": task,
            }
            for k, src in (("state", "observation.state"), ("action", "action"), ("front", "observation.images.front"),
                           ("wrist", "observation.images.wrist"), ("success", "next.success")):
                given[k].append(frame[src])
            given["task"].append(task)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    np.savez(out, **{k: np.stack(v) for k, v in given.items()})


if __name__ == "__main__":
    main()
