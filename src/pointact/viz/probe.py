"""Does a policy use the cloud? Teacher-forced R², input-gradient saliency per object, displacement sensitivity.

On held-out episodes of an episode store, with the checkpoint's own inference chain
(:func:`pointact.viz.rerun_viewer.policy_inputs`):

- **R²** per action dimension (and per phase: equal thirds of each episode by default) of the
  predicted chunk against the demonstrated one, teacher-forced (every frame's own observation),
  over all valid (frame, chunk step) pairs: ``1 - SS_res / SS_tot`` in robot units.
- **Saliency**: per point ``s_p = sum_a |d(sum_h a_hat[h, a]) / d feat_p|_1`` (normalised actions, the
  point's feature row). An object's *saliency share* is the sum of ``s_p`` over its points divided by
  the total, next to its *point share* (its fraction of the points); ``ratio = saliency share / point
  share`` above 1 means the policy's gradient concentrates there.
- **Displacement**: the object's points (``coord`` and the xyz-valued feature columns) moved by
  ``displace_m`` along +x and along +y; the mean absolute change of the predicted chunk per action
  dimension (robot units), averaged over both directions.

Objects are point sets per frame: ``hand`` (points within ``hand_radius_m`` of the end effector,
``state[ee_state_slice]``), boxes given by name (world metres), and ``rest`` (every other point).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["ProbeConfig", "point_saliency", "probe", "save_probe_figure"]

_XYZ_COLUMNS = (("x", "y", "z"), ("dx_ee", "dy_ee", "dz_ee"))


@dataclass
class ProbeConfig:
    """What :func:`probe` measures.

    Attributes:
        episodes: store episodes to probe (``None``: those outside the run's ``data.episodes`` when the
            checkpoint records them, else the last fifth of the store, with a warning).
        max_frames: at most this many frames (evenly spaced over the chosen episodes).
        phases: equal time bins per episode for the per-phase R².
        boxes: ``{name: (xmin, ymin, zmin, xmax, ymax, zmax)}`` object boxes, world metres.
        hand_radius_m: points this close to the end effector form the ``hand`` object (``None``: no hand).
        displace_m: displacement of an object's points for the sensitivity test.
        batch_size: frames per forward pass.
    """

    episodes: tuple[int, ...] | None = None
    max_frames: int = 64
    phases: int = 3
    boxes: dict[str, tuple[float, float, float, float, float, float]] = field(default_factory=dict)
    hand_radius_m: float | None = 0.06
    displace_m: float = 0.05
    batch_size: int = 8

    def __post_init__(self) -> None:
        if self.max_frames < 2 or self.phases < 1 or self.batch_size < 1:
            raise ValueError(f"max_frames must be >= 2, phases and batch_size >= 1; got {self.max_frames}, "
                             f"{self.phases}, {self.batch_size}")
        if self.displace_m <= 0:
            raise ValueError(f"displace_m must be > 0 metres, got {self.displace_m}")
        for name, box in self.boxes.items():
            if len(box) != 6 or any(box[i] >= box[i + 3] for i in range(3)):
                raise ValueError(f"object box {name!r} must be xmin,ymin,zmin,xmax,ymax,zmax with min < max, got {box}")
        if name_clash := {"hand", "rest"} & set(self.boxes):
            raise ValueError(f"object names {sorted(name_clash)} are reserved; rename the boxes")


def _r2(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """R² per column of ``(N, A)`` arrays (NaN where the target is constant: variance below 1e-8, i.e.
    float32 rounding of a held value such as a closed gripper, which would give R² of -1e9)."""
    ss_res = ((pred - true) ** 2).sum(0)
    ss_tot = ((true - true.mean(0)) ** 2).sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ss_tot > 1e-8 * len(true), 1.0 - ss_res / ss_tot, np.nan)


def point_saliency(policy: Any, batch: dict) -> np.ndarray:
    """``(N_total,)`` saliency of every point of a collated batch (see the module docstring)."""
    import torch

    feat = batch["feat"].detach().clone().requires_grad_(True)
    total = torch.zeros(feat.shape[0])
    with torch.enable_grad():
        out = policy.predict_normalized(policy.build_context({**batch, "feat": feat}))  # (B, H, A)
        for a in range(out.shape[-1]):
            (grad,) = torch.autograd.grad(out[..., a].sum(), feat, retain_graph=a < out.shape[-1] - 1)
            total += grad.abs().sum(-1).float().cpu()
    return total.numpy()


def _object_masks(coord: np.ndarray, state: np.ndarray, cfg: ProbeConfig, ee: tuple[int, int]) -> dict[str, np.ndarray]:
    masks: dict[str, np.ndarray] = {}
    if cfg.hand_radius_m is not None and state.shape[0] >= ee[1]:
        masks["hand"] = np.linalg.norm(coord - state[ee[0] : ee[1]], axis=1) <= cfg.hand_radius_m
    for name, box in cfg.boxes.items():
        lo, hi = np.asarray(box[:3]), np.asarray(box[3:])
        masks[name] = np.all((coord >= lo) & (coord <= hi), axis=1)
    taken = np.zeros(len(coord), bool)
    for m in masks.values():
        taken |= m
    masks["rest"] = ~taken
    return masks


def _held_out(checkpoint: Path, store: Any, cfg: ProbeConfig) -> tuple[list[int], str]:
    if cfg.episodes is not None:
        return [int(e) for e in cfg.episodes], "given"
    tc = checkpoint / "train_config.json"
    trained = None
    if tc.is_file():
        trained = (json.loads(tc.read_text()).get("data") or {}).get("episodes")
    if trained:
        rest = sorted(set(range(store.num_episodes)) - {int(e) for e in trained})
        if rest:
            return rest, "not in the run's data.episodes"
    n = max(1, store.num_episodes // 5)
    logger.warning("the checkpoint does not record its training episodes: probing the last %d of %d episodes, which "
                   "may have been trained on; pass --episodes with held-out ones", n, store.num_episodes)
    return list(range(store.num_episodes - n, store.num_episodes)), "last fifth (may have been trained on)"


def probe(checkpoint: str | Path, store_path: str | Path, cfg: ProbeConfig | None = None) -> dict[str, Any]:
    """Run the three probes; returns a JSON-friendly report (see the module docstring)."""
    from pointact.data import ChunkDataset
    from pointact.data.store import EpisodeStore
    from pointact.viz.rerun_viewer import policy_inputs

    cfg = cfg or ProbeConfig()
    checkpoint = Path(checkpoint)
    store = EpisodeStore(store_path)
    inputs = policy_inputs(checkpoint, store=store)
    policy = inputs.policy
    if not policy.config.uses_points:
        raise ValueError(f"checkpoint {checkpoint} ({policy.config.policy_type}) takes no point cloud: nothing to probe")
    episodes, how = _held_out(checkpoint, store, cfg)
    bad = [e for e in episodes if not 0 <= e < store.num_episodes]
    if bad:
        raise ValueError(f"episodes {bad} are not in the store {store.path} ({store.num_episodes} episodes)")
    H = int(policy.config.chunk_size)
    chunks = ChunkDataset(store, H)
    frames = _probe_frames(store, episodes, cfg.max_frames)
    acc = _ProbeSums()
    for b0 in range(0, len(frames), cfg.batch_size):
        _probe_batch(acc, inputs, store, chunks, frames[b0 : b0 + cfg.batch_size], cfg)
    return {"checkpoint": str(checkpoint), "store": str(store.path), "episodes": episodes, "episodes_from": how,
            "frames": len(frames), "chunk_size": H, "action_space": store.metadata.action_space,
            **acc.summary(H, cfg.phases), "displace_m": cfg.displace_m}


def _probe_frames(store: Any, episodes: list[int], max_frames: int) -> np.ndarray:
    """At most ``max_frames`` global frame indices spread evenly over ``episodes``."""
    frames = np.concatenate([np.arange(store.episode_starts[e], store.episode_starts[e] + store.episode_lengths[e])
                             for e in episodes])
    return frames[np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))]


@dataclass
class _ProbeSums:
    """Per-frame results of the probes, gathered batch by batch (see :meth:`summary`)."""

    preds: list[np.ndarray] = field(default_factory=list)  # (B, H, A) per batch
    demos: list[np.ndarray] = field(default_factory=list)  # (H, A) per frame
    valids: list[np.ndarray] = field(default_factory=list)  # (H,) per frame
    phase_of: list[int] = field(default_factory=list)
    sal_share: dict[str, list[float]] = field(default_factory=dict)
    pt_share: dict[str, list[float]] = field(default_factory=dict)
    sens: dict[str, list[np.ndarray]] = field(default_factory=dict)  # (B, A) per batch

    def summary(self, H: int, phases: int) -> dict[str, Any]:
        """``{"r2", "r2_by_phase", "objects"}`` of the report."""
        pred, demo, valid = np.concatenate(self.preds), np.stack(self.demos), np.stack(self.valids)
        phase = np.repeat(np.asarray(self.phase_of)[:, None], H, axis=1)
        r2 = _r2(pred[valid], demo[valid])
        r2_phase = {f"phase_{p}": _r2(pred[valid & (phase == p)], demo[valid & (phase == p)]).tolist()
                    for p in range(phases) if (valid & (phase == p)).sum() > 1}
        objects = {}
        for name in self.sal_share:
            s_share, p_share = float(np.mean(self.sal_share[name])), float(np.mean(self.pt_share[name]))
            objects[name] = {"saliency_share": s_share, "point_share": p_share,
                             "ratio": s_share / p_share if p_share > 0 else None}
            if name in self.sens:
                objects[name]["displacement_change"] = np.concatenate(self.sens[name]).mean(0).tolist()
        return {"r2": r2.tolist(), "r2_by_phase": r2_phase, "objects": objects}


def _probe_batch(acc: _ProbeSums, inputs: Any, store: Any, chunks: Any, gs: np.ndarray, cfg: ProbeConfig) -> None:
    """The three probes on the frames ``gs``: teacher-forced chunks, saliency shares, displacement changes."""
    import torch

    from pointact.data import collate_samples

    policy = inputs.policy
    samples = []
    for g in gs:
        obs = {k: v for k, v in store.get_frame(int(g)).items() if k not in ("action", "episode_index", "frame_index")}
        samples.append(inputs.transforms(obs, None))
        demo, pad = chunks.action_chunk(int(g))
        acc.demos.append(demo)
        acc.valids.append(~pad)
        e = int(store.episode_index[g])
        acc.phase_of.append(min(cfg.phases - 1, int(cfg.phases * store.frame_index[g] / store.episode_lengths[e])))
    batch = collate_samples(samples)
    with torch.no_grad():
        base = policy.predict_action_chunk(batch).float().cpu().numpy()  # (B, H, A)
    acc.preds.append(base)
    sal = point_saliency(policy, batch)
    offsets = np.concatenate([[0], batch["offset"].numpy()])
    ee = tuple(inputs.point_cloud.ee_state_slice)
    masks = [_object_masks(np.asarray(s["coord"]), np.asarray(s["state"]), cfg, ee) for s in samples]
    for i, m in enumerate(masks):
        s_i = sal[offsets[i] : offsets[i + 1]]
        for name, mask in m.items():
            acc.sal_share.setdefault(name, []).append(float(s_i[mask].sum() / max(s_i.sum(), 1e-12)))
            acc.pt_share.setdefault(name, []).append(float(mask.mean()))
    for name in masks[0]:
        if name != "rest":
            acc.sens.setdefault(name, []).append(_displacement_change(inputs, samples, masks, name, base, cfg))


def _displacement_change(inputs: Any, samples: list[dict], masks: list[dict[str, np.ndarray]], name: str,
                         base: np.ndarray, cfg: ProbeConfig) -> np.ndarray:
    """Mean absolute change of each action dimension ``(B, A)`` when object ``name``'s points move by
    ``cfg.displace_m`` along x, then along y (the two moves averaged)."""
    import torch

    from pointact.data import collate_samples

    names = inputs.feature_names
    xyz_cols = [[names.index(c) for c in group] for group in _XYZ_COLUMNS if all(c in names for c in group)]
    change = np.zeros((len(samples), int(inputs.policy.config.action_dim)))
    for axis in (0, 1):
        moved = []
        for s, m in zip(samples, masks):
            mask = m[name]
            coord, feat = np.array(s["coord"]), np.array(s["feat"])
            coord[mask, axis] += cfg.displace_m
            for cols in xyz_cols:
                feat[mask, cols[axis]] += cfg.displace_m
            moved.append({**s, "coord": coord, "feat": feat})
        with torch.no_grad():
            out = inputs.policy.predict_action_chunk(collate_samples(moved)).float().cpu().numpy()
        change += np.abs(out - base).mean(1) / 2
    return change


def save_probe_figure(report: dict[str, Any], path: str | Path) -> Path:
    """A PNG of a :func:`probe` report: teacher-forced R² per action dimension (all frames and each phase),
    each object's saliency share next to its point share, and the chunk's change per action dimension when
    the object's points move by ``displace_m``. Returns ``path``."""
    from pointact.eval.plots import pyplot, save_figure
    from pointact.viz.rerun_viewer import dim_names

    plt = pyplot()
    dims = dim_names(report["action_space"], len(report["r2"]), "a")
    rows = {"all": report["r2"], **report["r2_by_phase"]}
    objects = report["objects"]
    fig, (ax_r2, ax_sal, ax_disp) = plt.subplots(1, 3, figsize=(13.0, 3.6))
    x = np.arange(len(dims), dtype=np.float64)
    width = 0.8 / len(rows)
    for i, (name, r2) in enumerate(rows.items()):
        ax_r2.bar(x - 0.4 + width * (i + 0.5), [np.nan if v is None else v for v in r2], width,
                  label=name.replace("_", " "))
    ax_r2.set_xticks(x, dims)
    ax_r2.set_ylim(min(0.0, *[v for r in rows.values() for v in r if v is not None and v == v]) - 0.05, 1.25)
    ax_r2.set_yticks([t for t in ax_r2.get_yticks() if t <= 1.0])
    ax_r2.axhline(0.0, color="black", lw=0.6)
    ax_r2.set_title(f"teacher-forced R² ({report['frames']} frames)", fontsize=10)
    ax_r2.legend(fontsize=7, ncol=len(rows), loc="upper center")
    names = list(objects)
    xo = np.arange(len(names), dtype=np.float64)
    ax_sal.bar(xo - 0.2, [objects[n]["saliency_share"] for n in names], 0.4, label="saliency share")
    ax_sal.bar(xo + 0.2, [objects[n]["point_share"] for n in names], 0.4, label="point share")
    for j, n in enumerate(names):
        if objects[n]["ratio"] is not None:
            top = max(objects[n]["saliency_share"], objects[n]["point_share"])
            ax_sal.text(j, top + 0.02, f"×{objects[n]['ratio']:.2f}", ha="center", fontsize=8)
    ax_sal.set_xticks(xo, names)
    ax_sal.set_ylim(0, 1.05)
    ax_sal.set_title("input-gradient saliency vs points (×: ratio)", fontsize=10)
    ax_sal.legend(fontsize=7)
    moved = [n for n in names if "displacement_change" in objects[n]]
    width = 0.8 / max(1, len(moved))
    for i, n in enumerate(moved):
        ax_disp.bar(x - 0.4 + width * (i + 0.5), objects[n]["displacement_change"], width, label=n)
    ax_disp.set_xticks(x, dims)
    ax_disp.set_title(f"|Δ predicted chunk| when an object moves {100 * report['displace_m']:g} cm", fontsize=10)
    ax_disp.set_ylabel("robot action units")
    if moved:
        ax_disp.legend(fontsize=7)
    return save_figure(fig, path)
