"""``pointact inspect DATASET``: summarise an episode store and render frames to PNG.

Prints episodes, frames, success rate, cameras, per-frame keys and per-dimension state / action
ranges; with ``--out`` it renders ``--frames`` evenly spaced frames (camera images, depth, and a
3-D scatter of the point cloud made by ``pointact.geometry.make_point_cloud``) to PNG files.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="path of an episode store (pointact collect / import)")
    parser.add_argument("--out", default=None, help="directory for PNG renders (none without it)")
    parser.add_argument("--frames", type=int, default=3, help="how many frames to render (evenly spaced)")
    parser.add_argument("--workspace-min", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                        help="crop box min corner for the rendered clouds (metres, world)")
    parser.add_argument("--workspace-max", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                        help="crop box max corner (metres, world)")
    parser.add_argument("--max-points", type=int, default=4096, help="points per rendered cloud")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _fmt_range(lo: list[float], hi: list[float]) -> str:
    return "  ".join(f"[{a:+.3g}, {b:+.3g}]" for a, b in zip(lo, hi))


def _print_summary(store) -> dict:
    s = store.summary()
    md = store.metadata
    lines = [
        f"episode store {store.path}",
        f"  episodes {store.num_episodes}   frames {store.num_frames}   fps {md.fps:g}   env {md.env or '-'}",
        f"  success rate {s['success_rate']:.2f}" if s["success_rate"] is not None else "  success rate -",
        f"  tasks ({len(md.task_names)}): {', '.join(md.task_names[:8])}{' ...' if len(md.task_names) > 8 else ''}",
        f"  cameras: {', '.join(f'{c} {md.image_hw.get(c)}' + (' +depth' if c in md.has_depth else '') for c in md.cameras)}"
        f"   depth on disk: {md.depth_unit}",
        "  per-frame keys: state, action, "
        + ", ".join(f"{k}/<cam>" for k in ("images", "depths", "K_cam", "T_world_cam"))
        + "".join(f", extra/{k}" for k in store.extra_keys()),
        f"  state ({md.state_dim}): {md.state_space or '-'}",
        f"  action ({md.action_dim}): {md.action_space or '-'}",
    ]
    if store.num_frames:
        lines.append(f"  state range:  {_fmt_range(s['state_min'], s['state_max'])}")
        lines.append(f"  action range: {_fmt_range(s['action_min'], s['action_max'])}")
        lengths = store.episode_lengths
        lines.append(f"  episode length: min {lengths.min()}  mean {lengths.mean():.1f}  max {lengths.max()}")
    print("\n".join(lines))  # noqa: T201 - CLI output
    return s


def render_frame(store, i: int, out_png: Path, cloud_cfg) -> Path:
    """One PNG of frame ``i``: every camera's RGB (and depth), plus the point cloud in 3-D."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pointact.geometry import make_point_cloud

    frame = store.get_frame(i)
    cams = store.metadata.cameras
    panels = [(c, "rgb") for c in cams] + [(c, "depth") for c in cams if c in frame["depths"]]
    ncol = len(panels) + 2  # the cloud takes two columns
    fig = plt.figure(figsize=(3.2 * ncol, 4.2), dpi=100)
    grid = fig.add_gridspec(1, ncol)
    for j, (cam, kind) in enumerate(panels):
        ax = fig.add_subplot(grid[0, j])
        if kind == "rgb":
            ax.imshow(frame["images"][cam])
            ax.set_title(f"{cam} RGB", fontsize=9)
        else:
            d = frame["depths"][cam]
            valid = d[d > 0]
            vmax = np.quantile(valid, 0.98) if valid.size else 1.0
            im = ax.imshow(np.where(d > 0, d, np.nan), cmap="viridis", vmin=valid.min() if valid.size else 0, vmax=vmax)
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="m")
            ax.set_title(f"{cam} depth", fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(grid[0, ncol - 2 :], projection="3d")
    try:
        coord, feat = make_point_cloud(frame, cloud_cfg)
        rgb = np.clip(feat[:, 3:6], 0, 1) if feat.shape[1] >= 6 else None
        ax.scatter(coord[:, 0], coord[:, 1], coord[:, 2], c=rgb, s=2, depthshade=False)
        lo, hi = coord.min(0), coord.max(0)
        mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3)
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(mid[2] - half, mid[2] + half)
        ax.set_xlabel("x (m)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
        ax.set_zlabel("z (m)", fontsize=8)
        ax.tick_params(labelsize=6)
        ax.set_title(f"point cloud ({len(coord)} pts, world)", fontsize=9)
    except ValueError as err:
        ax.set_title("no point cloud", fontsize=9)
        ax.text2D(0.02, 0.5, str(err)[:120], transform=ax.transAxes, fontsize=6, wrap=True)
        logger.warning("frame %d: no point cloud: %s", i, err)
    instr = frame["instruction"]
    fig.suptitle(f"frame {i} (episode {frame['episode_index']}, t={frame['frame_index']}): {instr[:80]}\n"
                 f"action {np.array2string(frame['action'], precision=3, max_line_width=200)}", fontsize=9)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png


def run(args: argparse.Namespace) -> int:
    from pointact.data.store import EpisodeStore, StoreError
    from pointact.geometry import PointCloudConfig

    try:
        store = EpisodeStore(args.dataset)
    except StoreError as err:
        logger.error("%s", err)
        return 1
    summary = _print_summary(store) if not args.json else store.summary()
    if args.json:
        print(json.dumps(summary, indent=2))  # noqa: T201 - CLI output
    if args.out is None or store.num_frames == 0 or args.frames <= 0:
        return 0
    cloud_cfg = PointCloudConfig(
        workspace_min=tuple(args.workspace_min) if args.workspace_min else None,
        workspace_max=tuple(args.workspace_max) if args.workspace_max else None,
        max_points=args.max_points,
    )
    idx = np.unique(np.linspace(0, store.num_frames - 1, args.frames).round().astype(int))
    for i in idx:
        path = render_frame(store, int(i), Path(args.out) / f"frame_{int(i):06d}.png", cloud_cfg)
        print(f"wrote {path}")  # noqa: T201 - CLI output
    return 0
