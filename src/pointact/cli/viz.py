"""``pointact viz STORE|CKPT``: a rerun recording of episodes — RGB-D views, the cloud the policy sees,
state and action chunks and, for a checkpoint, the predicted chunk next to the demonstrated one.

    pointact viz outputs/demo/episodes --episodes 0 --save out.rrd           # then: rerun out.rrd
    pointact viz outputs/demo/train/checkpoints/last --store outputs/demo/episodes --episodes 3 --save pred.rrd
    pointact viz data/so100 --spawn                                          # live viewer (needs a display)

Needs the ``viewer`` extra (``pip install 'pointact[viewer]'``: rerun-sdk).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

logger = logging.getLogger(__name__)


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(t) for t in text.split(",") if t.strip())


def _range(text: str) -> tuple[int, int]:
    a, _, b = text.partition(":")
    return int(a or 0), int(b) if b else 10**9


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="an episode store, or a checkpoint directory (then --store)")
    parser.add_argument("--store", default=None, help="the episode store to play (required with a checkpoint)")
    parser.add_argument("--episodes", type=_ints, default=(0,), help="comma-separated episode indices (default 0)")
    parser.add_argument("--frames", type=_range, default=None, metavar="A:B", help="frames A..B-1 of each episode")
    parser.add_argument("--every", type=int, default=1, help="log every N-th frame")
    parser.add_argument("--chunk-size", type=int, default=8, help="demonstrated chunk length H for a store alone")
    parser.add_argument("--delta-scale", type=float, default=None,
                        help="metres per unit of the xyz-delta actions, to draw chunks as 3-D paths (Meta-World: 0.01)")
    parser.add_argument("--absolute-xyz", action="store_true",
                        help="actions[:3] are absolute target positions (keyframe policies): draw the targets")
    parser.add_argument("--no-images", action="store_true", help="log only clouds and chunks (smaller recordings)")
    parser.add_argument("--saliency", action="store_true",
                        help="with a checkpoint: also the cloud coloured by input-gradient saliency")
    parser.add_argument("--save", default=None, help="write the recording to this .rrd file")
    parser.add_argument("--spawn", action="store_true", help="stream to a new rerun viewer (needs a display)")


def run(args: argparse.Namespace) -> int:
    from pointact.data.store import StoreError
    from pointact.viz.rerun_viewer import ViewerConfig, record

    path = Path(args.path)
    checkpoint = path if (path / "config.json").is_file() else None
    store = args.store or (None if checkpoint else str(path))
    if store is None:
        logger.error("%s is a checkpoint: pass the episode store to play with --store STORE", path)
        return 1
    try:
        cfg = ViewerConfig(episodes=args.episodes, frames=args.frames, every=args.every, chunk_size=args.chunk_size,
                           delta_scale_m=args.delta_scale, absolute_xyz=args.absolute_xyz,
                           images=not args.no_images,
                           saliency=args.saliency)
        out = record(store, cfg, checkpoint=checkpoint, save=args.save, spawn=args.spawn)
    except (ValueError, StoreError, ImportError) as err:
        logger.error("%s", err)
        return 1
    print(json.dumps(out))  # noqa: T201 - CLI output
    return 0
