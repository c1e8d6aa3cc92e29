"""``pointact import {libero,rlbench,lerobot} SRC... --out STORE``: datasets -> an episode store.

    pointact import libero ~/LIBERO/datasets/libero_spatial/*.hdf5 --out data/libero_spatial
    pointact import rlbench ~/rlbench_data/train --out data/rlbench10            # the 10 HybridVLA tasks
    pointact import lerobot ~/datasets/my_so100 --out data/so100

Every importer appends to ``--out`` and skips what is already there, so an interrupted import is
resumed by running the same command again.
"""

from __future__ import annotations

import argparse
import json
import logging

logger = logging.getLogger(__name__)


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="source", metavar="SOURCE", required=True)

    lib = sub.add_parser("libero", help="original LIBERO HDF5 demos, replayed in the simulator for depth")
    lib.add_argument("hdf5", nargs="+", help="HDF5 files or folders of them (searched for *.hdf5)")
    lib.add_argument("--out", required=True, help="episode store to create or append to")
    lib.add_argument("--suite", default=None, help="spatial|object|goal|10|90 (default: from the folder / task name)")
    lib.add_argument("--cameras", type=_csv, default=["agentview"], help="comma-separated (agentview,robot0_eye_in_hand)")
    lib.add_argument("--image-size", type=int, default=256, help="rendered image size in pixels")
    lib.add_argument("--max-demos", type=int, default=None, help="at most this many demos per file")
    lib.add_argument("--no-model-xml", action="store_true",
                     help="do not load each demo's recorded model (fixture placement) before replaying")

    rlb = sub.add_parser("rlbench", help="raw RLBench demos (dataset_generator.py layout), keyframe samples")
    rlb.add_argument("root", help="folder with <task>/variation*/episodes/episode*/ or <task>/all_variations/")
    rlb.add_argument("--out", required=True, help="episode store to create or append to")
    rlb.add_argument("--tasks", type=_csv, default=None, help="comma-separated tasks (default: the 10 HybridVLA tasks)")
    rlb.add_argument("--cameras", type=_csv, default=["front"], help="comma-separated cameras (default front)")
    rlb.add_argument("--episodes-per-task", type=int, default=100, help="demos per task (default 100)")
    rlb.add_argument("--all-frames", action="store_true", help="store every frame, not only decision points")
    rlb.add_argument("--no-crop", action="store_true", help="keep depth outside the workspace box")

    ler = sub.add_parser("lerobot", help="a LeRobot dataset (v2.1 / v3.0 on disk)")
    ler.add_argument("src", help="dataset root (contains meta/info.json)")
    ler.add_argument("--out", required=True, help="episode store to create or append to")
    for p in (lib, rlb):
        p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.source == "libero":
        from pointact.envs.libero.importer import expand_hdf5_paths, import_libero

        paths = expand_hdf5_paths(args.hdf5)
        if not paths:
            raise SystemExit(f"no *.hdf5 files found in {args.hdf5}")
        counts = import_libero(paths, args.out, suite=args.suite, cameras=tuple(args.cameras),
                               image_size=args.image_size, max_demos_per_file=args.max_demos,
                               use_model_xml=not args.no_model_xml, progress=not args.no_progress)
    elif args.source == "rlbench":
        from pointact.envs.rlbench.importer import HYBRIDVLA_TASKS, import_rlbench

        counts = import_rlbench(args.root, args.out, tasks=tuple(args.tasks or HYBRIDVLA_TASKS),
                                cameras=tuple(args.cameras), episodes_per_task=args.episodes_per_task,
                                all_frames=args.all_frames, crop=not args.no_crop, progress=not args.no_progress)
    else:
        from pointact.data.lerobot import import_lerobot

        counts = import_lerobot(args.src, args.out)
    print(json.dumps({"store": str(args.out), **counts}, default=str))  # noqa: T201 - CLI output
    return 0
