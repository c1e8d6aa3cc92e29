"""``pointact probe CKPT STORE``: does the policy use the cloud? (teacher-forced R², saliency, displacement)

    pointact probe outputs/demo/train/checkpoints/last outputs/demo/episodes --episodes 140,141,142 \\
        --object puck=-0.1,0.55,0.0,0.1,0.75,0.06 --json probe.json --plot probe.png

Prints R² per action dimension (and per phase of the episodes), each object's share of the input-gradient
saliency next to its share of the points, and how much the predicted chunk moves when the object's
points are displaced. See ``pointact.viz.probe`` for the definitions.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

logger = logging.getLogger(__name__)


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(t) for t in text.split(",") if t.strip())


def _box(text: str) -> tuple[str, tuple[float, ...]]:
    name, _, nums = text.partition("=")
    try:
        box = tuple(float(v) for v in nums.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"--object {text!r}: NAME=xmin,ymin,zmin,xmax,ymax,zmax (metres)") from err
    if not name or len(box) != 6:
        raise argparse.ArgumentTypeError(f"--object {text!r}: NAME=xmin,ymin,zmin,xmax,ymax,zmax (metres)")
    return name, box


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="a checkpoint directory (save_pretrained / pointact train)")
    parser.add_argument("store", help="the episode store to probe on")
    parser.add_argument("--episodes", type=_ints, default=None, help="held-out episode indices (comma-separated)")
    parser.add_argument("--max-frames", type=int, default=64, help="frames probed, evenly spaced (default 64)")
    parser.add_argument("--phases", type=int, default=3, help="equal time bins per episode for R² (default 3)")
    parser.add_argument("--object", type=_box, action="append", default=[], metavar="NAME=XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                        help="an object as a world box in metres (repeatable); 'hand' and 'rest' are built in")
    parser.add_argument("--hand-radius", type=float, default=0.06, help="the hand object's radius, metres")
    parser.add_argument("--displace", type=float, default=0.05, help="displacement of an object's points, metres")
    parser.add_argument("--json", default=None, help="also write the report to this JSON file")
    parser.add_argument("--plot", default=None, help="also draw the report into this PNG (needs the viz extra)")


def _table(report: dict) -> str:
    from pointact.viz.rerun_viewer import dim_names

    dims = dim_names(report["action_space"], len(report["r2"]), "a")
    fmt = lambda v: "  nan" if v is None or v != v else f"{v:+.2f}"  # noqa: E731
    lines = [f"probe of {report['checkpoint']} on {report['frames']} frames of episodes {report['episodes']} "
             f"({report['episodes_from']})", "", "teacher-forced R² " + " ".join(f"{d:>8}" for d in dims),
             "  all             " + " ".join(f"{fmt(v):>8}" for v in report["r2"])]
    lines += [f"  {p:<16}" + " ".join(f"{fmt(v):>8}" for v in r) for p, r in report["r2_by_phase"].items()]
    lines += ["", f"object       saliency share   point share   ratio   |Δ chunk| per dim at {report['displace_m']:g} m"]
    for name, o in report["objects"].items():
        change = " ".join(f"{v:.3g}" for v in o.get("displacement_change", [])) or "-"
        ratio = f"{o['ratio']:.2f}" if o["ratio"] is not None else "-"
        lines.append(f"{name:<12} {o['saliency_share']:>14.3f} {o['point_share']:>13.3f} {ratio:>7}   {change}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from pointact.data.store import StoreError
    from pointact.viz.probe import ProbeConfig, probe

    try:
        cfg = ProbeConfig(episodes=args.episodes, max_frames=args.max_frames, phases=args.phases,
                          boxes=dict(args.object), hand_radius_m=args.hand_radius, displace_m=args.displace)
        report = probe(args.checkpoint, args.store, cfg)
    except (ValueError, StoreError) as err:
        logger.error("%s", err)
        return 1
    print(_table(report))  # noqa: T201 - CLI output
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    if args.plot:
        from pointact.viz.probe import save_probe_figure

        save_probe_figure(report, args.plot)
    return 0
