"""Datasets over an episode store, the transform chain, collate and normalisation statistics.

- :class:`ChunkDataset`: one sample per frame ``t`` with the action chunk ``a_t .. a_{t+H-1}``;
  past the episode end the last action is repeated and ``action_is_pad`` is True.
- Both sample only observed frames (:attr:`pointact.data.store.EpisodeStore.observed`): a store
  recorded with an observation stride has rendered cameras at some frames only, and its actions
  (every frame's) still fill the chunks.
- :class:`KeyframeDataset`: ``H = 1``; the target of frame ``t`` is the action at the next
  keyframe strictly after ``t``.
- :func:`make_dataset` runs the run's processor (``pointact.data.processor``: cloud -> augment ->
  VLM images), the same chain as at inference minus augmentation; :func:`collate_samples` makes
  the policy batch of ``docs/architecture.md``; :func:`compute_dataset_stats` the normalisation
  statistics.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from pointact.data.config import DataConfig
from pointact.data.frame_cache import FrameCache, copy_arrays, nbytes
from pointact.data.store import EpisodeStore
from pointact.data.transforms import Compose, Transform
from pointact.policy.normalize import NormStats, compute_norm_stats

logger = logging.getLogger(__name__)

__all__ = [
    "ChunkDataset",
    "KeyframeDataset",
    "collate_samples",
    "compute_dataset_stats",
    "make_dataset",
    "repeat_episodes_by_task",
]


def _open(store: EpisodeStore | str | os.PathLike) -> EpisodeStore:
    return store if isinstance(store, EpisodeStore) else EpisodeStore(store)


def _episode_indices(store: EpisodeStore, episodes: Sequence[int] | None) -> np.ndarray:
    """``episodes`` as int64 ``(E,)`` (``None`` = all of the store's), checked against the store."""
    n = store.num_episodes
    eps = np.arange(n) if episodes is None else np.asarray(list(episodes), dtype=np.int64)
    if len(eps) and (eps.min() < 0 or eps.max() >= n):
        raise ValueError(f"episodes {eps.tolist()} out of range: the store {store.path} has {n} episodes")
    return eps


class _StoreDataset(Dataset):
    """Shared plumbing: store, episode subset, per-sample rng, transforms, the per-frame cache.

    ``frame_cache_mb`` > 0 keeps, per store frame, what the leading transforms that draw no
    randomness make of it (:meth:`pointact.data.transforms.Compose.split_deterministic`: reading
    the frame, the voxelized cloud, the VLM views) until the cache holds that many MB
    (:class:`~pointact.data.frame_cache.FrameCache`); later epochs then skip the store read and the
    back-projection. Samples are the same with and without it (tested); each DataLoader worker
    process has its own.
    """

    def __init__(self, store, transforms: Transform | None, episodes: Sequence[int] | None, seed: int | None,
                 deterministic: bool = False, frame_cache_mb: float = 0.0):
        self.store = _open(store)
        self.transforms = transforms
        self.seed = seed
        self.deterministic = bool(deterministic)
        self.epoch = 0
        self.episodes = _episode_indices(self.store, episodes)
        if frame_cache_mb < 0:
            raise ValueError(f"frame_cache_mb must be >= 0 (0 = no cache), got {frame_cache_mb}")
        self.frame_cache_mb = float(frame_cache_mb)
        self._prefix: Transform | None = None
        self._rest: Transform | None = transforms
        if self.frame_cache_mb > 0 and isinstance(transforms, Compose):
            prefix, rest = transforms.split_deterministic()
            if prefix.transforms:
                self._prefix, self._rest = prefix, rest
        self.frame_cache = FrameCache(self.frame_cache_mb)

    def _frame(self, g: int) -> dict:
        """Store frame ``g`` after the cacheable prefix of the transforms (from the cache when there)."""
        if self._prefix is None:
            return self.store.get_frame(g)
        hit = self.frame_cache.get(g)
        if hit is not None:
            return hit
        sample = self._prefix(self.store.get_frame(g), None)
        if self.frame_cache.add(g, sample):
            if self.frame_cache.export_pending:
                self.frame_cache.export_if_full(self._distinct_frames())
            return copy_arrays(sample)
        return sample

    def export_frame_cache_to(self, path: str | os.PathLike | None) -> None:
        """Have the process whose cache first holds every frame the samples read write it to ``path``
        (:meth:`FrameCache.export_to <pointact.data.frame_cache.FrameCache.export_to>`; ``None`` turns it off).

        How a DataLoader worker hands its warm cache to the training process (which then builds the
        batches itself, :meth:`adopt_frame_cache`, and the worker's core computes). Set it before the
        workers start (they inherit it).
        """
        self.frame_cache.export_to(path)

    def _distinct_frames(self) -> np.ndarray:
        """The store frames the samples read, sorted, once (``frames`` is set by the subclass)."""
        if getattr(self, "_distinct", None) is None:
            self._distinct = np.unique(getattr(self, "frames", np.zeros(0, np.int64)))
        return self._distinct

    def adopt_frame_cache(self, path: str | os.PathLike) -> None:
        """Serve every frame from the cache another process exported (:meth:`export_frame_cache_to`).

        Replaces this process's own cache; refuses (``ValueError``, the cache unchanged) a file
        written for other frames or one that is not a whole export.
        """
        self.frame_cache.adopt(path, self._distinct_frames())

    def frame_cache_holds_all(self, probes: int = 16, margin: float = 1.25) -> bool:
        """Whether the per-frame cache is estimated to hold every frame the samples read.

        Runs the cacheable prefix on ``probes`` frames spread over the dataset (in this process, not
        cached) and compares ``margin`` x their mean size x the number of distinct frames with
        ``frame_cache_mb``; False without a cacheable prefix. Deterministic for a given store.
        """
        frames = self._distinct_frames()
        if self._prefix is None or len(frames) == 0:
            return False
        picks = frames[np.linspace(0, len(frames) - 1, min(probes, len(frames))).astype(np.int64)]
        mean = float(np.mean([nbytes(self._prefix(self.store.get_frame(int(g)), None)) for g in picks]))
        return self.frame_cache.fits(margin * mean * len(frames))

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation randomness of a seeded dataset (call once per epoch)."""
        self.epoch = int(epoch)

    def _rng(self, i: int) -> np.random.Generator:
        if self.seed is None:
            return np.random.default_rng()
        return np.random.default_rng([self.seed, self.epoch, int(i)])

    def _finish(self, sample: dict, i: int) -> dict:
        """The transforms after :meth:`_frame`'s prefix, with sample ``i``'s rng."""
        if self._rest is None:
            return sample
        return self._rest(sample, None if self.deterministic else self._rng(i))


class ChunkDataset(_StoreDataset):
    """Per-frame samples with ``action (H, A)`` and ``action_is_pad (H,)`` (raw obs + chunk).

    One sample per observed frame (every frame of a store recorded without an observation
    stride); the chunk holds the store's dense actions ``a_t .. a_{t+H-1}`` whatever the stride.

    Args:
        store: an :class:`EpisodeStore` or its path.
        chunk_size: H.
        transforms: per-sample chain (e.g. ``processor_transforms``), ``None`` = raw samples.
        episodes: episode indices to use (``None`` = all).
        seed: augmentation seed (``None`` = fresh OS entropy per sample).
        deterministic: run ``transforms`` without an rng (the inference chain: no random point
            sub-sampling, no augmentation), as evaluation and serving do.
        frame_cache_mb: per-frame cache of the deterministic transforms (see ``_StoreDataset``).
    """

    def __init__(self, store, chunk_size: int, transforms: Transform | None = None,
                 episodes: Sequence[int] | None = None, seed: int | None = None, deterministic: bool = False,
                 frame_cache_mb: float = 0.0):
        super().__init__(store, transforms, episodes, seed, deterministic, frame_cache_mb)
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.chunk_size = int(chunk_size)
        s = self.store
        starts, lengths = s.episode_starts[self.episodes], s.episode_lengths[self.episodes]
        frames = np.concatenate(
            [np.arange(a, a + n, dtype=np.int64) for a, n in zip(starts, lengths)]
        ) if len(starts) else np.zeros(0, np.int64)
        self.frames = frames[s.observed[frames]]  # the frames whose cameras were rendered

    def __len__(self) -> int:
        return len(self.frames)

    def action_chunk(self, g: int) -> tuple[np.ndarray, np.ndarray]:
        """``(action (H, A) float32, action_is_pad (H,) bool)`` for global frame ``g``."""
        s = self.store
        e = s.episode_index[g]
        end = s.episode_starts[e] + s.episode_lengths[e]
        idx = g + np.arange(self.chunk_size)
        pad = idx >= end
        actions = s.lowdim("action")
        return actions[np.minimum(idx, end - 1)].astype(np.float32), pad

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self.frames):
            raise IndexError(f"sample {i} out of range for a dataset of {len(self.frames)} frames")
        g = int(self.frames[i])
        sample = self._frame(g)
        sample["action"], sample["action_is_pad"] = self.action_chunk(g)
        return self._finish(sample, i)


class KeyframeDataset(_StoreDataset):
    """``H = 1`` samples whose target is the ``target`` row at the next keyframe after ``t``.

    Keyframes (within-episode indices) come from ``keyframes`` (``{episode: indices}``), from
    ``find_keyframes(episode_dict) -> indices`` (called with :meth:`EpisodeStore.episode`), or
    from a per-frame bool extra named ``keyframe_key``. ``sample_frames="keyframes"`` uses frame 0
    and every keyframe but the last as observations (PerAct); ``"all"`` every frame before the
    last keyframe. ``target``: ``"action"``, ``"state"`` or ``"extra/<key>"``. Frames whose cameras
    were not rendered (:attr:`pointact.data.store.EpisodeStore.observed`) are not observations.
    """

    def __init__(self, store, keyframes: dict[int, Sequence[int]] | None = None,
                 find_keyframes: Callable[[dict], np.ndarray] | None = None, keyframe_key: str | None = None,
                 transforms: Transform | None = None, target: str = "action", sample_frames: str = "keyframes",
                 episodes: Sequence[int] | None = None, seed: int | None = None, deterministic: bool = False,
                 frame_cache_mb: float = 0.0):
        super().__init__(store, transforms, episodes, seed, deterministic, frame_cache_mb)
        if sum(x is not None for x in (keyframes, find_keyframes, keyframe_key)) != 1:
            raise ValueError("give exactly one of keyframes, find_keyframes or keyframe_key")
        if sample_frames not in ("keyframes", "all"):
            raise ValueError(f"sample_frames must be 'keyframes' or 'all', got {sample_frames!r}")
        self.target = target
        s = self.store
        flags = s.lowdim(f"extra/{keyframe_key}").astype(bool).reshape(-1) if keyframe_key else None
        observed = s.observed
        obs_frames, tgt_frames = [], []
        for e in self.episodes.tolist():  # dataset construction only
            a, n = int(s.episode_starts[e]), int(s.episode_lengths[e])
            if keyframes is not None:
                kf = np.asarray(keyframes.get(e, ()), dtype=np.int64)
            elif find_keyframes is not None:
                kf = np.asarray(find_keyframes(s.episode(e)), dtype=np.int64)
            else:
                kf = np.flatnonzero(flags[a : a + n])
            kf = np.unique(kf)
            if len(kf) and (kf[0] < 0 or kf[-1] >= n):
                raise ValueError(f"episode {e}: keyframes {kf.tolist()} outside [0, {n})")
            kf = kf[kf > 0]
            if len(kf) == 0:
                logger.warning("episode %d has no keyframe after frame 0; skipped", e)
                continue
            t = np.concatenate([[0], kf[:-1]]) if sample_frames == "keyframes" else np.arange(kf[-1])
            t = t[observed[a + t]]
            nxt = kf[np.searchsorted(kf, t, side="right")]
            obs_frames.append(a + t)
            tgt_frames.append(a + nxt)
        self.frames = np.concatenate(obs_frames).astype(np.int64) if obs_frames else np.zeros(0, np.int64)
        self.target_frames = np.concatenate(tgt_frames).astype(np.int64) if tgt_frames else np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self.frames):
            raise IndexError(f"sample {i} out of range for a dataset of {len(self.frames)} samples")
        g, k = int(self.frames[i]), int(self.target_frames[i])
        sample = self._frame(g)
        sample["action"] = self.store.lowdim(self.target)[k][None].astype(np.float32)
        sample["action_is_pad"] = np.zeros(1, bool)
        sample["keyframe_index"] = int(self.store.frame_index[k])
        return self._finish(sample, i)


def make_dataset(cfg: DataConfig, train: bool = True, policy_config: Any = None) -> ChunkDataset | KeyframeDataset:
    """The dataset named by ``cfg``, its samples made by the run's processor.

    ``train`` enables augmentation and the per-sample rng (random point sub-sampling); without it
    every sample is exactly what evaluation and serving build from that frame.

    The processor (:func:`pointact.data.processor.build_processor` of ``policy_config``, ``cfg``
    and the store's metadata) is the dataset's ``processor`` attribute: what training writes into
    every checkpoint and what evaluation and serving run (augmentation off).
    """
    from pointact.data.processor import build_processor, processor_transforms

    if not cfg.root:
        raise ValueError("data.root is empty; set it to the episode store path (pointact collect / import)")
    store = EpisodeStore(cfg.root)
    processor = build_processor(policy_config, cfg, store)
    resolved = cfg.resolve(policy_config) if policy_config is not None else cfg
    transforms = processor_transforms(processor, resolved.augment if train else None, resolved.layout,
                                      resolved.yaw_centre())
    episodes = cfg.episodes
    if cfg.task_repeat and train:
        episodes = repeat_episodes_by_task(store, episodes, cfg.task_repeat)
    if cfg.keyframes_from is not None:
        ds = KeyframeDataset(store, keyframe_key=cfg.keyframes_from, transforms=transforms, target=cfg.keyframe_target,
                             sample_frames=cfg.keyframe_samples, episodes=episodes, seed=cfg.seed,
                             deterministic=not train, frame_cache_mb=cfg.frame_cache_mb)
    else:
        ds = ChunkDataset(store, processor.chunk_size, transforms, episodes=episodes, seed=cfg.seed,
                          deterministic=not train, frame_cache_mb=cfg.frame_cache_mb)
    ds.processor = processor
    return ds


def repeat_episodes_by_task(store: EpisodeStore | str | os.PathLike, episodes: Sequence[int] | None,
                            task_repeat: dict[str, int]) -> tuple[int, ...]:
    """``episodes`` (``None`` = all) with every episode of task ``t`` listed ``task_repeat[t]`` times
    (tasks of ``task_repeat`` that the store does not hold: a warning that names the store's tasks).

    The datasets index samples by position in this list, so a repeated episode's copies are
    distinct samples (their own augmentation draws) and the sampler's epochs stay exact.
    """
    s = _open(store)
    tasks = np.asarray(s.tasks, dtype=object)
    absent = sorted(set(task_repeat) - set(tasks.tolist()))
    if absent:  # an experiment's oversampling also runs on stores of other tasks (``pointact demo --tasks``)
        logger.warning("data.task_repeat names tasks %s that the store %s does not hold (its tasks: %s): "
                       "they are not oversampled", absent, s.path, sorted(set(tasks.tolist())))
    eps = _episode_indices(s, episodes)
    counts = np.array([task_repeat.get(t, 1) for t in tasks[eps]], dtype=np.int64)
    return tuple(int(e) for e in np.repeat(eps, counts))


def compute_dataset_stats(store: EpisodeStore | str | os.PathLike, keys: Sequence[str] = ("state", "action"),
                          episodes: Sequence[int] | None = None) -> dict[str, NormStats]:
    """Normalisation statistics of per-frame arrays (``"state"``, ``"action"``, ``"extra/<k>"``)."""
    s = _open(store)
    if s.num_frames == 0:
        raise ValueError(f"the store {s.path} has no frames; record episodes before computing statistics")
    sel = None
    if episodes is not None:
        sel = np.isin(s.episode_index, np.asarray(list(episodes), dtype=np.int64))
    out = {}
    for k in keys:
        x = s.lowdim(k)
        out[k] = compute_norm_stats(x[sel] if sel is not None else x)
    return out


def compute_feature_stats(dataset: Dataset, max_samples: int = 256) -> NormStats:
    """Statistics of the per-point ``feat`` columns of up to ``max_samples`` evenly spaced samples.

    Clouds are built by the dataset's own transforms, so the statistics describe exactly what the
    policy sees (``PolicyConfig.feat_norm``).
    """
    n = len(dataset)
    if n == 0:
        raise ValueError("the dataset is empty: no point features to compute statistics from")
    idx = np.unique(np.linspace(0, n - 1, min(n, max_samples)).round().astype(np.int64))
    return compute_norm_stats(np.concatenate([np.asarray(dataset[int(i)]["feat"], np.float32) for i in idx]))


_STACK_KEYS = {"state": torch.float32, "action": torch.float32, "action_is_pad": torch.bool}
_SCALAR_KEYS = ("episode_index", "frame_index", "keyframe_index", "aug_yaw_rad")


def collate_samples(samples: list[dict]) -> dict[str, Any]:
    """Samples (after the processor's transforms) -> the policy batch of ``docs/architecture.md``.

    ``coord (N_total, 3)`` / ``feat (N_total, C)`` concatenated with cumulative ``offset (B,)``
    int64 (no padding); ``state (B, S)``, ``action (B, H, A)`` float32, ``action_is_pad (B, H)``
    bool; ``images`` list (per sample) of lists of uint8 views; ``instruction`` list of str;
    optional ``vlm_tokens (B, L, D)`` padded to the longest with ``vlm_mask (B, L)``.
    """
    if not samples:
        raise ValueError("collate_samples got an empty list")
    b = len(samples)
    batch: dict[str, Any] = {}
    if "coord" in samples[0]:
        counts = [len(s["coord"]) for s in samples]
        batch["coord"] = torch.from_numpy(np.concatenate([np.asarray(s["coord"], np.float32) for s in samples]))
        batch["feat"] = torch.from_numpy(np.concatenate([np.asarray(s["feat"], np.float32) for s in samples]))
        batch["offset"] = torch.from_numpy(np.cumsum(counts).astype(np.int64))
    for key, dtype in _STACK_KEYS.items():
        if key in samples[0]:
            shapes = {np.shape(s[key]) for s in samples}
            if len(shapes) != 1:
                raise ValueError(f"samples have different {key} shapes {sorted(shapes)}; they cannot be batched")
            batch[key] = torch.as_tensor(np.stack([np.asarray(s[key]) for s in samples]), dtype=dtype)
    images = []
    for s in samples:
        im = s.get("images", [])
        images.append([im[c] for c in sorted(im)] if isinstance(im, dict) else list(im))
    batch["images"] = images
    batch["instruction"] = [str(s.get("instruction", "")) for s in samples]
    if "vlm_tokens" in samples[0]:
        toks = [torch.as_tensor(np.asarray(s["vlm_tokens"]), dtype=torch.float32) for s in samples]
        lmax = max(t.shape[0] for t in toks)
        out = torch.zeros(b, lmax, toks[0].shape[-1])
        mask = torch.zeros(b, lmax, dtype=torch.bool)
        for j, t in enumerate(toks):  # B small tensors copied once per batch, not per point
            out[j, : t.shape[0]] = t
            given = samples[j].get("vlm_mask")
            mask[j, : t.shape[0]] = torch.as_tensor(np.asarray(given), dtype=torch.bool) if given is not None else True
        batch["vlm_tokens"], batch["vlm_mask"] = out, mask
    for key in _SCALAR_KEYS:
        if key in samples[0]:
            batch[key] = torch.as_tensor(np.asarray([s[key] for s in samples]))
    return batch
