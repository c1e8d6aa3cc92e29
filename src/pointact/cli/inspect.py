"""``pointact inspect DATASET``: summarise an episode store and render frames to PNG.

Prints episodes, frames, success rate, cameras, per-frame keys and per-dimension state / action
ranges; with ``--out`` it renders ``--frames`` evenly spaced frames (camera images, depth, and a
3-D scatter of the point cloud made by ``pointact.geometry.make_point_cloud``) to PNG files.
``--calib`` checks every camera's pose against the recorded end-effector and the other cameras
(:mod:`pointact.geometry.calibration`), prints per-camera residuals, refines flagged cameras and
writes an overlay image per camera (``calib_<cam>.png`` under ``--out``, default the store).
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
    parser.add_argument("--calib", action="store_true",
                        help="check camera calibration: end-effector and cross-view residuals per camera, refine "
                             "flagged cameras, write overlay images")
    parser.add_argument("--reference", default=None, help="--calib: a camera known to be right (needed when two "
                                                          "cameras disagree)")
    parser.add_argument("--calib-frames", type=int, default=10, help="--calib: frames used, spread over the episodes")
    parser.add_argument("--ee-slice", type=int, nargs=2, default=(0, 3), metavar=("START", "STOP"),
                        help="--calib: state columns of the end-effector xyz (metres, world)")
    parser.add_argument("--write-calibration", default=None, metavar="FILE",
                        help="--calib: write the (refined) camera poses as a calibration JSON "
                             "(pointact.geometry.calibration.load_calibration, RealSenseSource)")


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
    keyframes = _keyframe_summary(store)
    if keyframes is not None:
        s["keyframes"] = keyframes
        counts = np.array(keyframes["per_episode"])
        lines.append(f"  keyframes ({keyframes['source']}): per episode min {counts.min()}  mean {counts.mean():.1f}  "
                     f"max {counts.max()}")
        for e, kf in list(keyframes["episodes"].items())[:3]:
            lines.append(f"    episode {e} ({store.tasks[int(e)]}, {store.episode_lengths[int(e)]} frames): {kf}")
    print("\n".join(lines))  # noqa: T201 - CLI output
    return s


def _keyframe_summary(store) -> dict | None:
    """Keyframes of the store's episodes (stored, or computed for Meta-World and LIBERO stores), JSON-friendly."""
    from pointact.envs.keyframes import store_keyframes

    if store.num_episodes == 0:
        return None
    found = store_keyframes(store)
    if found is None:
        return None
    per_episode, source = found
    return {"source": source, "per_episode": [len(v) for v in per_episode.values()],
            "episodes": {str(e): [int(i) for i in v] for e, v in per_episode.items()}}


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


def _calib_overlay(store, frames, report: dict, cam: str, out_png: Path) -> Path:
    """Camera ``cam``'s middle calibration frame with the recorded end-effector positions projected
    by the recorded pose (red) and by the refined pose (green), and the other cameras' points
    projected by the recorded pose, coloured by their depth disagreement with this camera."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pointact.geometry import organized_points, project_points

    mid = len(frames.frame_ids) // 2
    image = store.get_frame(int(frames.frame_ids[mid]), depths=False)["images"][cam]
    depth = frames.depths[cam][mid]
    K, T = frames.K_cam[cam], frames.T_world_cam[cam]
    h, w = depth.shape
    fig, ax = plt.subplots(figsize=(5.2, 5.2 * h / w + 0.6), dpi=120)
    ax.imshow(image)
    others = [c for c in frames.cameras if c != cam]
    if others:
        pts = []
        for o in others:
            xyz, valid = organized_points(frames.depths[o][mid], frames.K_cam[o], frames.T_world_cam[o])
            pts.append(xyz[valid][::3])
        uv, z = project_points(np.concatenate(pts), K, T)
        u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        meas = depth[v[ok], u[ok]]
        seen = meas > 0
        err = np.abs(meas[seen] - z[ok][seen])
        sc = ax.scatter(uv[ok][seen, 0], uv[ok][seen, 1], c=np.minimum(err, 0.05) * 100, s=1.5, cmap="magma",
                        vmin=0, vmax=5, alpha=0.6)
        fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.04, label="other cameras vs this depth (cm)")
    uv_ee, z_ee = project_points(frames.ee_world, K, T)
    front = z_ee > 0
    ax.plot(uv_ee[front, 0], uv_ee[front, 1], "o-", color="red", ms=3, lw=1, label="end-effector, recorded pose")
    refined = report[cam].get("refined_T_world_cam")
    if refined is not None:
        uv_r, z_r = project_points(frames.ee_world, K, np.asarray(refined))
        ax.plot(uv_r[z_r > 0, 0], uv_r[z_r > 0, 1], "o-", color="lime", ms=3, lw=1, label="end-effector, refined pose")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.legend(fontsize=6, loc="lower left")
    r = report[cam]
    ax.set_title(f"{cam}: {'FLAGGED' if r['flagged'] else 'ok'}  ee nearest {100 * r['ee_nearest_m']:.1f} cm", fontsize=8)
    ax.axis("off")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png


def _run_calib(store, args: argparse.Namespace) -> int:
    from pointact.geometry.calibration import CalibrationFrames, calibration_report, save_calibration

    frames = CalibrationFrames.from_store(store, frames=args.calib_frames, ee_state_slice=tuple(args.ee_slice))
    report = calibration_report(frames, reference=args.reference)
    lines = [f"calibration check of {store.path} ({len(frames.frame_ids)} frames; residuals in mm)",
             f"  {'camera':<12} {'ee in view':>10} {'ee depth res':>12} {'ee nearest':>10} {'cross-view':>10}  verdict (cross-view: median over the other cameras)"]
    for cam, r in report.items():
        cross = float(np.median(list(r["cross_view_m"].values()))) if r["cross_view_m"] else float("nan")
        lines.append(f"  {cam:<12} {100 * r['ee_in_view']:>9.0f}% {1000 * r['ee_depth_residual_m']:>12.1f} "
                     f"{1000 * r['ee_nearest_m']:>10.1f} {1000 * cross:>10.2f}  "
                     f"{'FLAGGED: ' if r['flagged'] else ''}{r['verdict']}")
    out_dir = Path(args.out) if args.out else Path(store.path)
    for cam in frames.cameras:
        lines.append(f"  overlay: {_calib_overlay(store, frames, report, cam, out_dir / f'calib_{cam}.png')}")
    if args.write_calibration:
        poses = {c: np.asarray(r.get("refined_T_world_cam", frames.T_world_cam[c])) for c, r in report.items()}
        save_calibration(args.write_calibration, poses, frames.K_cam,
                         info={"source": str(store.path), "refined": [c for c, r in report.items() if r["flagged"]]})
        lines.append(f"  calibration written to {args.write_calibration}")
    print("\n".join(lines))  # noqa: T201 - CLI output
    (out_dir / "calib_report.json").write_text(json.dumps(report, indent=2))
    return 0


def run(args: argparse.Namespace) -> int:
    from pointact.data.store import EpisodeStore, StoreError
    from pointact.geometry import PointCloudConfig

    try:
        store = EpisodeStore(args.dataset)
    except StoreError as err:
        logger.error("%s", err)
        return 1
    if args.json:
        summary = store.summary()
        keyframes = _keyframe_summary(store)
        if keyframes is not None:
            summary["keyframes"] = keyframes
    else:
        summary = _print_summary(store)
    if args.json:
        print(json.dumps(summary, indent=2))  # noqa: T201 - CLI output
    if args.calib:
        try:
            return _run_calib(store, args)
        except ValueError as err:
            logger.error("%s", err)
            return 1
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
