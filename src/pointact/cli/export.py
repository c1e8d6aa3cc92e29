"""``pointact export lerobot STORE OUT``: an episode store -> a LeRobot v3.0 dataset (RGB-D, cameras, stats).

    pointact export lerobot outputs/demo/episodes data/demo_lerobot
    pointact export lerobot data/mw data/mw_lerobot --rgb-codec hevc-lossless --depth-min 0.2 --depth-max 3

RGB is AV1 by default, as LeRobot's own encoder writes it (``--rgb-codec hevc-lossless`` for bit-exact
frames). Depth is written in LeRobot's own encoding (12-bit ``gray12le`` HEVC, lossless, log quantisation by
default) with its parameters in ``meta/info.json``; each camera's ``K_cam`` / ``T_world_cam`` goes into
its features' ``info``, so ``pointact import lerobot OUT`` rebuilds the same clouds.
"""

from __future__ import annotations

import argparse
import json
import logging

logger = logging.getLogger(__name__)


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(t) for t in text.split(",") if t.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="target", metavar="TARGET", required=True)
    ler = sub.add_parser("lerobot", help="a LeRobot v3.0 dataset folder")
    ler.add_argument("store", help="episode store (pointact collect / import)")
    ler.add_argument("out", help="dataset folder to write (must be new or empty; --overwrite replaces it)")
    ler.add_argument("--rgb-codec", choices=("av1", "hevc-lossless", "h264"), default="av1",
                     help="RGB videos: LeRobot's default AV1 (lossy yuv420p, played by LeRobot and browsers; "
                          "the default), bit-exact HEVC, or lossy h264")
    ler.add_argument("--depth-min", type=float, default=0.01, help="depth at code 0, metres (LeRobot default 0.01)")
    ler.add_argument("--depth-max", type=float, default=10.0, help="depth at code 4095, metres (LeRobot default 10)")
    ler.add_argument("--depth-shift", type=float, default=3.5, help="pre-log shift, metres (LeRobot default 3.5)")
    ler.add_argument("--depth-linear", action="store_true", help="linear instead of log depth quantisation")
    ler.add_argument("--episodes", type=_ints, default=None, help="comma-separated store episode indices")
    ler.add_argument("--robot-type", default=None, help="info.json robot_type (default the store's env)")
    ler.add_argument("--episodes-per-file", type=int, default=1000, help="episodes per data / video file")
    ler.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")


def run(args: argparse.Namespace) -> int:
    from pointact.data.lerobot_depth import DepthQuantization
    from pointact.data.lerobot_export import LeRobotExportConfig, export_lerobot
    from pointact.data.store import StoreError

    try:
        cfg = LeRobotExportConfig(
            rgb_codec=args.rgb_codec,
            depth=DepthQuantization(args.depth_min, args.depth_max, args.depth_shift, not args.depth_linear),
            episodes=args.episodes, robot_type=args.robot_type, episodes_per_file=args.episodes_per_file,
            overwrite=args.overwrite)
        summary = export_lerobot(args.store, args.out, cfg)
    except (ValueError, StoreError) as err:
        logger.error("%s", err)
        return 1
    print(json.dumps(summary))  # noqa: T201 - CLI output
    return 0
