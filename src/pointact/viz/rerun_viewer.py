"""A 3-D viewer on rerun: per frame, the RGB-D views, the cloud the policy sees, state / action chunks, predictions.

Entity tree of a recording (timelines ``frame``: global store frame, ``t``: frame in its episode)::

    world                                   z-up world frame (metres)
    world/cams/<cam>                        Transform3D = T_world_cam, Pinhole = K_cam (OpenCV, RDF)
    world/cams/<cam>/rgb | depth            the camera's RGB image and depth (metres; rerun back-projects it)
    world/cloud                             the policy's input cloud: after crop, voxels and sampling
                                            (the checkpoint's processor, ``pointact.data.processor``), coloured
                                            by its rgb features; every feature column as AnyValues
    world/cloud_saliency                    (checkpoint, ``saliency``) the cloud coloured by input-gradient saliency
    world/workspace                         the crop box
    world/chunk/demo | pred                 the demonstrated / predicted action chunk as a 3-D path from the
                                            hand (xyz-delta actions x ``delta_scale_m``), or through the
                                            targets (``absolute_xyz``: keyframe / anchor-point policies)
    state/<name>, action/<name>             time series of the state and the executed action
    chunk/<name>/demo | pred                the (H,) chunk of every action dimension at this frame
    instruction                             the episode's instruction (text)

The cloud comes from :func:`policy_inputs` (a store: the recipe given; a checkpoint: its own recipe
and data chain), the one place that builds the inference data chain.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointact.registry import require_extra

logger = logging.getLogger(__name__)

__all__ = ["PolicyInputs", "ViewerConfig", "default_blueprint", "dim_names", "log_episode", "policy_inputs", "record",
           "scene_eye"]


def _rerun():
    return require_extra("rerun", "viewer", "the 3-D viewer (rerun-sdk)")


@dataclass
class ViewerConfig:
    """What :func:`log_episode` shows.

    Attributes:
        episodes: store episodes to log, in order.
        frames: ``(start, stop)`` frames of each episode (``None`` = all).
        every: log every ``every``-th frame.
        chunk_size: H of the demonstrated chunk (a checkpoint's own H when one is given).
        delta_scale_m: metres per action unit of the first three action dimensions (xyz deltas) for
            drawing chunks as 3-D paths from the hand (``state[:3]``); ``None`` draws no path.
            Meta-World: 0.01 (its ``action_scale``).
        absolute_xyz: the first three action dimensions are absolute target positions (world metres:
            keyframe / point-anchored policies); chunks are drawn as those targets (points joined by a
            path) instead of deltas from the hand.
        point_radius_m: radius of the drawn cloud points.
        images: log the camera images and depth (large recordings); the cloud is always logged.
        saliency: with a checkpoint, also log ``world/cloud_saliency``: the cloud coloured by each point's
            input-gradient saliency (:func:`pointact.viz.probe.point_saliency`; blue low, red at or above the
            frame's 95th percentile).
    """

    episodes: tuple[int, ...] = (0,)
    frames: tuple[int, int] | None = None
    every: int = 1
    chunk_size: int = 8
    delta_scale_m: float | None = None
    absolute_xyz: bool = False
    point_radius_m: float = 0.006
    images: bool = True
    saliency: bool = False

    def __post_init__(self) -> None:
        if self.every < 1 or self.chunk_size < 1:
            raise ValueError(f"every and chunk_size must be >= 1, got {self.every} and {self.chunk_size}")
        if self.delta_scale_m is not None and self.delta_scale_m <= 0:
            raise ValueError(f"delta_scale_m must be > 0 metres per action unit or None, got {self.delta_scale_m}")


@dataclass
class PolicyInputs:
    """The inference data chain (raw observation -> policy sample) and, for a checkpoint, the policy.

    ``transforms(obs, rng)`` returns the sample (``coord (N, 3)``, ``feat (N, C)``, ``state``, VLM
    ``images``) of ``docs/architecture.md``; ``make_batch(obs)`` the collated batch of one.
    """

    transforms: Callable[[dict, Any], dict]
    point_cloud: Any  # the recipe the cloud is made with (``PointCloudConfig``; None: the policy reads no cloud)
    feature_names: list[str] = field(default_factory=list)
    policy: Any = None
    make_batch: Callable[[dict], dict] | None = None


def _feature_names(point_cloud: Any) -> list[str]:
    from pointact.geometry import FEATURE_LAYOUTS

    if point_cloud is None:
        return []
    names = {"xyz": ["x", "y", "z"], "rgb": ["r", "g", "b"], "ee": ["dx_ee", "dy_ee", "dz_ee"],
             "normal": ["nx", "ny", "nz"]}
    out: list[str] = []
    for group, width in FEATURE_LAYOUTS[point_cloud.features]:
        out += names.get(group, [f"{group}_{i}" for i in range(width)])[:width]
    return out


def policy_inputs(checkpoint: str | Path | None = None, point_cloud: Any = None,
                  cameras: tuple[str, ...] = (), store: Any = None) -> PolicyInputs:
    """The inference chain the viewer draws the cloud with: a checkpoint's processor (exactly what
    ``pointact eval`` and ``pointact serve`` run), or, for a store alone, a processor built from
    ``point_cloud`` and the store's metadata (``store`` required then).

    ``cameras`` only matter for a checkpoint written before processors existed that does not name
    its views (or to pick the views shown for a store alone).
    """
    from pointact.data.processor import Preprocessor, build_processor, load_checkpoint_policy

    if checkpoint is not None:
        model = load_checkpoint_policy(checkpoint, legacy_cameras=cameras or None,
                                       store=getattr(store, "path", None))
        p = model.processor
        pc = p.cloud_config() if p.use_points else None
        return PolicyInputs(model.preprocessor.transforms, pc, _feature_names(pc), model.policy,
                            lambda obs: model.batch([obs]))
    if store is None:
        raise ValueError("policy_inputs without a checkpoint needs the episode store (store=...)")
    from pointact.data.config import DataConfig

    data = DataConfig(point_cloud=point_cloud, vlm_cameras=tuple(cameras), image_size=None, chunk_size=1,
                      use_points=True)
    pc_proc = build_processor(None, data, store, source="viewer")
    return PolicyInputs(Preprocessor(pc_proc).transforms, pc_proc.cloud_config(), _feature_names(point_cloud))


def default_point_cloud(store: Any) -> Any:
    """The store's usual recipe: Meta-World's crop + 1 cm voxels for Meta-World stores, else the default."""
    from pointact.geometry import PointCloudConfig

    if store.metadata.env.lower().startswith("metaworld"):
        from pointact.envs.metaworld import metaworld_point_cloud_config

        return metaworld_point_cloud_config()
    return PointCloudConfig()


def dim_names(space: str, dim: int, prefix: str) -> list[str]:
    """Names of the ``dim`` dimensions a store's ``state_space`` / ``action_space`` text describes: its
    top-level comma-separated items (commas inside brackets or parentheses belong to an item) when there
    are exactly ``dim`` of them, else ``prefix0 .. prefix{dim-1}`` (the text is free prose, e.g. Meta-World's
    ``"hand xyz delta (1 = 1 cm, clipped to [-1, 1]) + gripper effort [-1 open, 1 close]"``)."""
    items, depth, cur = [], 0, ""
    for ch in space:
        depth += (ch in "([{") - (ch in ")]}")
        if ch == "," and depth == 0:
            items.append(cur.strip())
            cur = ""
        else:
            cur += ch
    items.append(cur.strip())
    if len(items) == dim and all(items):
        return items
    return [f"{prefix}{i}" for i in range(dim)]


def _chunk_path(state: np.ndarray, actions: np.ndarray, scale: float) -> np.ndarray:
    """``(H + 1, 3)`` hand positions: ``state[:3]`` then the cumulative xyz deltas x ``scale`` (metres)."""
    return np.vstack([state[None, :3], state[None, :3] + np.cumsum(actions[:, :3], axis=0) * scale])


# a light background: simulated scenes' clouds are mostly dark grey (robot, furniture), lost on black
_SCENE_BACKGROUND = (225, 225, 230)


def scene_eye(coord: np.ndarray) -> dict[str, np.ndarray]:
    """A starting eye for the 3-D views (``default_blueprint``'s ``eye_position`` / ``eye_target``): the
    centre of the ``(N, 3)`` cloud's bounding box, seen from the robot's right rear, above (z-up world
    with the scene in front of the robot along +y, as Meta-World and LIBERO), about two cloud sizes back."""
    lo, hi = coord.min(0), coord.max(0)
    size = max(float((hi - lo).max()), 0.1)
    return {"eye_target": (lo + hi) / 2, "eye_position": (lo + hi) / 2 + np.array([0.75, -1.0, 0.8]) * 1.4 * size}


def default_blueprint(cameras: list[str] | tuple[str, ...], action_names: list[str], saliency: bool = False,
                      eye_position: Any = None, eye_target: Any = None) -> Any:
    """The layout a recording opens with: the 3-D scene (cloud, crop box, cameras, demonstrated chunk in
    green, predicted in red) large on the left, with ``saliency`` the saliency-coloured cloud beside it,
    and on the right each camera's RGB, the chunk of every action dimension (demo and prediction) and
    the state / action time series. Side panels start collapsed. ``action_names``: entity-path parts;
    ``eye_position`` / ``eye_target``: the 3-D views' starting eye (world metres; ``None``: rerun's own)."""
    import rerun.blueprint as rrb

    eye = None if eye_target is None else rrb.EyeControls3D(position=eye_position, look_target=eye_target,
                                                            eye_up=(0.0, 0.0, 1.0))
    # the camera images and depth stay in their 2-D views: back-projected depth would hide the policy's cloud
    images = [f"- world/cams/{cam}/{kind}" for cam in cameras for kind in ("rgb", "depth")]
    scene = [rrb.Spatial3DView(origin="world", name="cloud · chunk (green demo, red predicted)",
                               contents=["+ world/**", "- world/cloud_saliency", *images], eye_controls=eye,
                               background=_SCENE_BACKGROUND)]
    if saliency:
        scene.append(rrb.Spatial3DView(origin="world", name="saliency (blue low, red high)", eye_controls=eye,
                                       background=_SCENE_BACKGROUND,
                                       contents=["+ world/cloud_saliency", "+ world/chunk/**", "+ world/workspace"]))
    side = rrb.Vertical(
        rrb.Horizontal(*[rrb.Spatial2DView(origin=f"world/cams/{cam}", name=cam,
                                           contents=[f"+ world/cams/{cam}/rgb"]) for cam in cameras]),
        rrb.Horizontal(*[rrb.BarChartView(origin=f"chunk/{nm}", name=f"{nm} chunk") for nm in action_names]),
        rrb.Horizontal(rrb.TimeSeriesView(origin="state", name="state"),
                       rrb.TimeSeriesView(origin="action", name="action")),
    )
    return rrb.Blueprint(rrb.Horizontal(*scene, side, column_shares=[2] * len(scene) + [2]), collapse_panels=True)


def log_episode(rec: Any, store: Any, inputs: PolicyInputs, cfg: ViewerConfig) -> dict[str, Any]:
    """Log ``cfg.episodes`` of ``store`` into the rerun recording ``rec``; returns counts and, with a policy,
    the per-frame mean absolute error of the predicted chunk vs the demonstrated one (robot units)."""
    rr = _rerun()
    from pointact.data import ChunkDataset

    md = store.metadata
    H = int(inputs.policy.config.chunk_size) if inputs.policy is not None else cfg.chunk_size
    chunks = ChunkDataset(store, H)
    names_s, names_a = ([rr.escape_entity_path_part(n) for n in dim_names(space, dim, prefix)]
                        for space, dim, prefix in ((md.state_space, md.state_dim, "s"),
                                                   (md.action_space, md.action_dim, "a")))
    _log_world(rec, rr, inputs)
    blueprint_sent = False
    n_logged, points, errors = 0, [], []
    for e in cfg.episodes:
        if not 0 <= e < store.num_episodes:
            raise ValueError(f"episode {e} is not in the store {store.path} ({store.num_episodes} episodes)")
        a, n = int(store.episode_starts[e]), int(store.episode_lengths[e])
        lo_t, hi_t = cfg.frames if cfg.frames is not None else (0, n)
        for t in range(max(0, lo_t), min(n, hi_t), cfg.every):
            g = a + t
            obs = store.get_frame(g, images=True, depths=True)
            rec.set_time("frame", sequence=g)
            rec.set_time("t", sequence=t)
            if t == lo_t:
                rec.log("instruction", rr.TextDocument(f"episode {e}: {obs['instruction']}"))
            _log_cameras(rec, rr, md, obs, cfg)
            raw = {k: v for k, v in obs.items() if k not in ("action", "episode_index", "frame_index")}
            sample = inputs.transforms(raw, None)
            coord = _log_cloud(rec, rr, inputs, sample, cfg)
            points.append(len(coord))
            if not blueprint_sent:  # the 3-D views start looking at the first cloud
                rec.send_blueprint(default_blueprint(md.cameras, names_a, saliency=cfg.saliency and inputs.policy
                                                     is not None, **scene_eye(coord)))
                blueprint_sent = True
            state = obs["state"]
            for i, nm in enumerate(names_s):
                rec.log(f"state/{nm}", rr.Scalars(float(state[i])))
            for i, nm in enumerate(names_a):
                rec.log(f"action/{nm}", rr.Scalars(float(obs["action"][i])))
            demo, pad = chunks.action_chunk(g)
            demo = demo[~pad]
            pred = None
            if inputs.policy is not None:
                pred = _log_prediction(rec, rr, inputs, sample, coord, cfg)
                errors.append(float(np.abs(pred[: len(demo)] - demo).mean()))
            _log_chunks(rec, rr, md, cfg, names_a, state, demo, pred)
            n_logged += 1
    out: dict[str, Any] = {"frames": n_logged, "points_mean": float(np.mean(points)) if points else 0.0}
    if errors:
        out["pred_vs_demo_mae"] = float(np.mean(errors))
    return out


def _log_world(rec: Any, rr: Any, inputs: PolicyInputs) -> None:
    """The static scene: z-up world axes and, when the point-cloud config has one, the workspace box."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    pc = inputs.point_cloud
    if pc is not None and pc.workspace_min is not None:
        lo, hi = np.asarray(pc.workspace_min), np.asarray(pc.workspace_max)
        rec.log("world/workspace", rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=[(110, 110, 120)],
                                              fill_mode="MajorWireframe"), static=True)


def _log_cameras(rec: Any, rr: Any, md: Any, obs: dict, cfg: ViewerConfig) -> None:
    """Every camera with finite calibration: its pose and pinhole, and with ``cfg.images`` its RGB and depth."""
    for cam in md.cameras:
        K, T = obs["K_cam"][cam], obs["T_world_cam"][cam]
        if not (np.isfinite(K).all() and np.isfinite(T).all()):
            continue
        h, w = md.image_hw[cam]
        rec.log(f"world/cams/{cam}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        rec.log(f"world/cams/{cam}", rr.Pinhole(image_from_camera=K, width=w, height=h,
                                                camera_xyz=rr.ViewCoordinates.RDF))
        if cfg.images:
            rec.log(f"world/cams/{cam}/rgb", rr.Image(obs["images"][cam]))
            if cam in obs["depths"]:
                rec.log(f"world/cams/{cam}/depth", rr.DepthImage(obs["depths"][cam], meter=1.0))


def _log_cloud(rec: Any, rr: Any, inputs: PolicyInputs, sample: dict, cfg: ViewerConfig) -> np.ndarray:
    """The policy's point cloud of ``sample`` (colours when its features hold rgb, every feature as a
    value); returns its coordinates ``(N, 3)`` in metres."""
    coord, feat = np.asarray(sample["coord"]), np.asarray(sample["feat"])
    names = inputs.feature_names if len(inputs.feature_names) == feat.shape[1] else [
        f"f{i}" for i in range(feat.shape[1])]
    colors = np.clip(feat[:, 3:6], 0, 1) if names[3:6] == ["r", "g", "b"] else None
    rec.log("world/cloud", rr.Points3D(coord, colors=colors, radii=cfg.point_radius_m))
    rec.log("world/cloud", rr.AnyValues(**{nm: feat[:, i] for i, nm in enumerate(names)}))
    return coord


def _log_prediction(rec: Any, rr: Any, inputs: PolicyInputs, sample: dict, coord: np.ndarray,
                    cfg: ViewerConfig) -> np.ndarray:
    """The policy's action chunk for ``sample`` ``(H, A)``; with ``cfg.saliency`` its point saliency is logged."""
    import torch

    from pointact.data import collate_samples

    with torch.no_grad():
        pred = inputs.policy.predict_action_chunk(collate_samples([sample]))[0].float().cpu().numpy()
    if cfg.saliency:
        from pointact.viz.probe import point_saliency

        sal = point_saliency(inputs.policy, collate_samples([sample]))
        # saliency is heavy-tailed: scale to its 95th percentile so more than a few points show
        u = np.clip(sal / max(float(np.quantile(sal, 0.95)), 1e-12), 0.0, 1.0)[:, None]
        rgb = (u * np.array([230, 40, 40]) + (1 - u) * np.array([40, 60, 230])).astype(np.uint8)
        rec.log("world/cloud_saliency", rr.Points3D(coord, colors=rgb, radii=cfg.point_radius_m))
        rec.log("world/cloud_saliency", rr.AnyValues(saliency=sal))
    return pred


def _log_chunks(rec: Any, rr: Any, md: Any, cfg: ViewerConfig, names_a: list[str], state: np.ndarray,
                demo: np.ndarray, pred: np.ndarray | None) -> None:
    """The demonstrated (and predicted) chunk per action dimension and, where it can be placed, as a 3-D path."""
    for i, nm in enumerate(names_a):
        rec.log(f"chunk/{nm}/demo", rr.BarChart(demo[:, i]))
        if pred is not None:
            rec.log(f"chunk/{nm}/pred", rr.BarChart(pred[:, i]))
    draw = md.action_dim >= 3 and (cfg.absolute_xyz or (cfg.delta_scale_m is not None and md.state_dim >= 3))
    for name, chunk, colour in (("demo", demo, (40, 200, 80)), ("pred", pred, (230, 60, 60))):
        if not draw or chunk is None:
            continue
        xyz = chunk[:, :3] if cfg.absolute_xyz else _chunk_path(state, chunk, cfg.delta_scale_m)
        rec.log(f"world/chunk/{name}", rr.LineStrips3D([xyz], colors=[colour], radii=0.004))
        if cfg.absolute_xyz:
            rec.log(f"world/chunk/{name}_targets", rr.Points3D(xyz, colors=[colour], radii=0.012))

def record(store_path: str | Path, cfg: ViewerConfig, *, checkpoint: str | Path | None = None,
           point_cloud: Any = None, save: str | Path | None = None, spawn: bool = False,
           cameras: tuple[str, ...] = ()) -> dict[str, Any]:
    """Open the store (and checkpoint), log ``cfg`` into a recording, save it to ``save`` (``.rrd``) or
    stream it to a spawned viewer (``spawn``, needs a display). Returns :func:`log_episode`'s counts plus ``"saved"``."""
    rr = _rerun()
    from pointact.data.store import EpisodeStore

    store = EpisodeStore(store_path)
    inputs = policy_inputs(checkpoint, point_cloud or default_point_cloud(store), cameras or tuple(store.cameras),
                           store=store)
    if cfg.delta_scale_m is None and store.metadata.env.lower().startswith("metaworld"):
        cfg = ViewerConfig(**{**cfg.__dict__, "delta_scale_m": 0.01})
    if save is None and not spawn:
        raise ValueError("nothing to do: pass save='out.rrd' (--save) or spawn=True (--spawn, needs a display)")
    rec = rr.RecordingStream("pointact_viz")
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(save))
    else:
        rec.spawn()
    out = log_episode(rec, store, inputs, cfg)
    rec.flush()
    rec.disconnect()
    if save is not None:
        logger.info("saved %s; open it with `rerun %s`", save, save)
    out["saved"] = str(save) if save is not None else None
    return out
