"""Run with the python of ``.venv-lerobot``: LeRobot's own ``LeRobotDataset`` reads a dataset folder.

Usage: ``load_dataset.py ROOT OUT.npz``. Opens ``LeRobotDataset("local/export", root=ROOT)`` (LeRobot's
code, video decoding through its pyav path) and writes, per item in order: every non-video feature,
the task string, and each video feature's frame as uint8 ``(H, W, C)``; plus ``info.json`` as LeRobot
parsed it (``meta_info``, JSON) and LeRobot's version.
"""

import json
import sys

import numpy as np
from lerobot import __version__ as lerobot_version
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main():
    root, out = sys.argv[1], sys.argv[2]
    ds = LeRobotDataset("local/export", root=root, video_backend="pyav")
    video_keys = list(ds.meta.video_keys)
    arrays: dict[str, list] = {}
    tasks = []
    for i in range(len(ds)):
        item = ds[i]
        tasks.append(item["task"])
        for key, value in item.items():
            if key == "task":
                continue
            x = value.numpy()
            if key in video_keys:  # LeRobot gives float (C, H, W) in [0, 1]
                x = np.rint(np.moveaxis(x, 0, -1) * 255).astype(np.uint8)
            arrays.setdefault(key, []).append(x)
    np.savez(out, **{k: np.stack(v) for k, v in arrays.items()}, task=np.array(tasks),
             meta_info=np.array(json.dumps(ds.meta.info)), lerobot_version=np.array(lerobot_version),
             num_episodes=np.array(ds.num_episodes), video_keys=np.array(video_keys))


if __name__ == "__main__":
    main()
