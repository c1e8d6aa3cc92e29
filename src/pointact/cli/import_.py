"""``pointact import {libero,rlbench,lerobot} SRC... --out STORE``: datasets -> an episode store.

    pointact import libero ~/LIBERO/datasets/libero_spatial/*.hdf5 --out data/libero_spatial
    pointact import rlbench ~/rlbench_data/train --out data/rlbench10            # the 10 HybridVLA tasks
    pointact import lerobot ~/datasets/my_so100 --out data/so100 --camera-file cams.json

Every importer appends to ``--out`` and skips what is already there, so an interrupted import is
resumed by running the same command again.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from pointact.cli.errors import report_error

logger = logging.getLogger(__name__)


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _ints(text: str) -> list[int]:
    return [int(t) for t in _csv(text)]


def _cam_key(text: str) -> tuple[str, str]:
    cam, sep, key = text.partition("=")
    if not sep or not cam.strip() or not key.strip():
        raise argparse.ArgumentTypeError(f"{text!r} is not CAM=KEY, e.g. front=observation.images.front_depth")
    return cam.strip(), key.strip()


def _camera_file(path: str) -> tuple[dict, dict]:
    """``{cam: K_cam (3, 3)}``, ``{cam: T_world_cam (4, 4)}`` from a JSON camera file."""
    import numpy as np

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise SystemExit(f"camera file {path}: {err}") from err
    K, T = {}, {}
    for cam, params in data.items():
        if not isinstance(params, dict) or "K_cam" not in params or "T_world_cam" not in params:
            raise SystemExit(f'camera file {path}: camera {cam!r} needs "K_cam" (3x3) and "T_world_cam" (4x4)')
        K[cam], T[cam] = np.asarray(params["K_cam"], np.float32), np.asarray(params["T_world_cam"], np.float32)
    return K, T


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="source", metavar="SOURCE", required=True)

    lib = sub.add_parser("libero", help="original LIBERO HDF5 demos, replayed in the simulator for depth")
    lib.add_argument("hdf5", nargs="+", help="HDF5 files or folders of them (searched for *.hdf5)")
    lib.add_argument("--out", required=True, help="episode store to create or append to")
    lib.add_argument("--suite", default=None, help="spatial|object|goal|10|90 (default: from the folder / task name)")
    lib.add_argument("--cameras", type=_csv, default=["agentview"],
                     help="comma-separated: agentview, robot0_eye_in_hand (the protocol's), frontview, sideview, "
                          "birdview (extra fixed views, e.g. for `inspect --calib`)")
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

    ler = sub.add_parser("lerobot", help="a LeRobot dataset (v2.1 / v3.0 on disk), depth included")
    ler.add_argument("src", help="dataset root (contains meta/info.json)")
    ler.add_argument("--out", required=True, help="episode store to create or append to")
    ler.add_argument("--camera-file", default=None,
                     help='JSON {"<cam>": {"K_cam": 3x3, "T_world_cam": 4x4 camera->world (OpenCV)}} for cameras '
                          "whose parameters are not in the dataset's metadata")
    ler.add_argument("--no-camera-params", action="store_true",
                     help="import depth cameras without parameters (their point clouds cannot be made)")
    ler.add_argument("--depth-quant", default=None, metavar="MIN,MAX,SHIFT,log|linear",
                     help="quantisation of 12-bit depth videos whose metadata lacks it (metres), e.g. 0.01,10,3.5,log "
                          "or lerobot-defaults")
    ler.add_argument("--depth-scale", type=float, default=None,
                     help="metres per stored unit for depth images, and per grey level for legacy 8-bit depth videos")
    ler.add_argument("--depth-unit", choices=("mm", "m"), default="mm",
                     help="how the store keeps depth: uint16 mm (default) or float32 m")
    ler.add_argument("--depth-key", type=_cam_key, action="append", default=None, metavar="CAM=KEY",
                     help="the depth feature of camera CAM, for one the dataset's metadata does not flag as depth "
                          "(info.is_depth_map); repeatable")
    ler.add_argument("--state-key", default="observation.state", help="parquet column of the state")
    ler.add_argument("--action-key", default="action", help="parquet column of the action")
    ler.add_argument("--episodes", type=_ints, default=None, help="comma-separated LeRobot episode indices")
    for p in (lib, rlb):
        p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Exit 1 with one line on stderr naming the file when a source is missing, unreadable or not
    of the importer's format (``pointact -v import ...`` shows the traceback)."""
    try:
        return _import(args)
    except (OSError, ValueError) as err:
        return report_error(f"import {args.source}", err, args)


def _import(args: argparse.Namespace) -> int:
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
        from pointact.data.lerobot_depth import DepthQuantization

        K, T = _camera_file(args.camera_file) if args.camera_file else ({}, {})
        try:
            counts = import_lerobot(
                args.src, args.out, state_key=args.state_key, action_key=args.action_key, intrinsics=K, extrinsics=T,
                require_camera_params=not args.no_camera_params, depth_scale=args.depth_scale,
                depth_quantization=DepthQuantization.parse(args.depth_quant) if args.depth_quant else None,
                episodes=args.episodes, depth_unit=args.depth_unit,
                depth_keys=dict(args.depth_key) if args.depth_key else None)
        except ValueError as err:
            logger.error("%s", err)
            return 1
    print(json.dumps({"store": str(args.out), **counts}, default=str))  # noqa: T201 - CLI output
    return 0
