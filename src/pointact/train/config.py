"""Training configuration: typed, torch-free dataclasses validated in ``__post_init__``.

A :class:`TrainConfig` holds everything a run needs: the policy config (a
``pointact.policy`` ``PolicyConfig``, any registered subclass), the data config (a
``pointact.data`` ``DataConfig``), the optimiser, the learning-rate schedule and the loop
settings. Named experiments live in :mod:`pointact.train.experiments`; command-line overrides in
:mod:`pointact.train.overrides`; JSON (``train_config.json``) in :mod:`pointact.config_io`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pointact.config_io import JsonConfig, from_dict, strip_legacy_tags, to_dict
from pointact.data.config import DataConfig
from pointact.policy.config import PolicyConfig

MixedPrecision = Literal["bf16", "no"]
LoggerKind = Literal["tensorboard", "wandb", "none"]


@dataclass
class OptimConfig(JsonConfig):
    """AdamW. ``lr`` is the peak learning rate (reached at the end of warm-up).

    Biases, norm weights and 1-D parameters get no weight decay. ``fused``: torch's single-kernel
    AdamW (one pass over every parameter instead of ~10 ops per tensor; see ``docs/performance.md``);
    ``None`` = fused wherever every parameter is a floating tensor on a device torch fuses for (CPU,
    CUDA). It rounds differently from the per-tensor loop (~3e-8 per
    step), so ``False`` reproduces runs made before it.
    """

    lr: float = 5e-5
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    weight_decay: float = 1e-4
    grad_clip_norm: float = 1.0  # max global L2 norm of the gradients; 0 disables clipping
    fused: bool | None = None

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"optim.lr must be > 0, got {self.lr}; set --optim.lr=5e-5 (the paper's value)")
        betas = tuple(float(b) for b in self.betas)
        if len(betas) != 2 or not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"optim.betas must be two numbers in [0, 1), got {self.betas}; e.g. --optim.betas=0.9,0.95")
        self.betas = betas  # type: ignore[assignment]
        if not self.eps > 0:
            raise ValueError(f"optim.eps must be > 0, got {self.eps}; e.g. --optim.eps=1e-8")
        if self.weight_decay < 0:
            raise ValueError(f"optim.weight_decay must be >= 0, got {self.weight_decay}")
        if self.grad_clip_norm < 0:
            raise ValueError(f"optim.grad_clip_norm must be >= 0 (0 disables clipping), got {self.grad_clip_norm}")


@dataclass
class ScheduleConfig(JsonConfig):
    """Linear warm-up from 0 to ``optim.lr`` over ``warmup_steps``, then ``decay`` to ``min_lr_ratio * lr``."""

    warmup_steps: int = 1000
    decay: Literal["cosine", "constant"] = "cosine"
    min_lr_ratio: float = 0.0  # final lr = min_lr_ratio * optim.lr (cosine only)

    def __post_init__(self) -> None:
        if self.warmup_steps < 0:
            raise ValueError(f"schedule.warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.decay not in ("cosine", "constant"):
            raise ValueError(f"schedule.decay must be 'cosine' or 'constant', got {self.decay!r}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"schedule.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")


@dataclass
class TrainConfig(JsonConfig):
    """One training run.

    ``global_batch_size`` is the number of samples per optimiser step over all processes;
    each process draws ``global_batch_size / (world_size * grad_accum_steps)`` samples per
    micro-step, so the optimisation does not depend on how many GPUs run it.
    Intervals are in optimiser steps; 0 disables evaluation (``eval_every``).
    """

    name: str = "custom"
    policy: PolicyConfig | None = None  # any registered policy config (tagged by policy_type in JSON)
    data: DataConfig | None = None
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    steps: int = 30_000
    global_batch_size: int = 128
    grad_accum_steps: int = 1
    num_workers: int = 4
    # torch compute threads per process; None = the cores left after the data workers
    # (cores // processes on the node - num_workers, at least 1), see pointact.train.threads
    num_threads: int | None = None
    seed: int = 0
    mixed_precision: MixedPrecision = "bf16"
    gradient_checkpointing: bool = False
    # frozen VLM: cache its features per frame here ("" = encode every step); "{run_dir}" stands for the run
    # directory, so "{run_dir}/vlm_cache" keeps a run's cache with the run (see vlm_cache_path)
    vlm_cache_dir: str = ""
    cpu: bool = False  # force CPU even where a GPU is available
    # DDP: tolerate trainable parameters that get no gradient (PointACT's regression head leaves the
    # last decoder block's point MLP unused); False saves a graph traversal per step when none are unused
    find_unused_parameters: bool = True
    dist_timeout_s: int = 7200  # DDP collective timeout: other processes wait this long for the main one's eval
    log_every: int = 50
    ckpt_every: int = 1000
    eval_every: int = 0
    keep_last_n: int = 3
    best_metric: str = "train/loss"  # a logged key, e.g. "eval/success_rate"
    best_mode: Literal["min", "max"] = "min"
    output_dir: str = ""  # "" -> outputs/<name>
    # fine-tuning: start from this trained policy checkpoint (expert kept, embodiment parts re-initialised
    # where they differ; see pointact.train.init_from); "" = from scratch / pretrained_ptv3_path
    init_from: str = ""
    init_reinit: tuple[str, ...] = ()  # groups re-initialised even when they fit: "state", "action"
    logger: LoggerKind = "tensorboard"
    wandb_project: str = "pointact"

    def __post_init__(self) -> None:
        if not self.name or any(c in self.name for c in "/\\ "):
            raise ValueError(f"name must be a non-empty string without '/', '\\' or spaces, got {self.name!r}")
        positive = ("steps", "global_batch_size", "grad_accum_steps", "log_every", "ckpt_every", "keep_last_n",
                    "dist_timeout_s")
        for key in positive:
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{key} must be an integer >= 1, got {value!r}; set --{key}=N")
        if self.global_batch_size % self.grad_accum_steps:
            raise ValueError(
                f"global_batch_size ({self.global_batch_size}) must be divisible by grad_accum_steps "
                f"({self.grad_accum_steps}); change one of --global_batch_size / --grad_accum_steps"
            )
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0 (0 = never), got {self.eval_every}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.num_threads is not None and (
            not isinstance(self.num_threads, int) or isinstance(self.num_threads, bool) or self.num_threads < 1
        ):
            raise ValueError(f"num_threads must be None (automatic) or an integer >= 1, got {self.num_threads!r}; "
                             "set --num_threads=N or --num_threads=none")
        if self.mixed_precision not in ("bf16", "no"):
            raise ValueError(f"mixed_precision must be 'bf16' or 'no', got {self.mixed_precision!r}")
        if self.logger not in ("tensorboard", "wandb", "none"):
            raise ValueError(f"logger must be 'tensorboard', 'wandb' or 'none', got {self.logger!r}")
        if self.best_mode not in ("min", "max"):
            raise ValueError(f"best_mode must be 'min' or 'max', got {self.best_mode!r}")
        self.init_reinit = tuple(self.init_reinit)
        bad = [g for g in self.init_reinit if g not in ("state", "action")]
        if bad:
            raise ValueError(f"init_reinit takes 'state' and/or 'action', got {bad}; e.g. --init_reinit=action")
        if self.init_reinit and not self.init_from:
            raise ValueError("init_reinit needs init_from; set --init_from=CHECKPOINT_DIR or drop --init_reinit")
        self._check_policy_matches_data()
        augment = getattr(self.data, "augment", None)
        if self.vlm_cache_dir and augment is not None and augment.augments_images:
            raise ValueError(
                "vlm_cache_dir is set but data.augment augments the VLM views (image_brightness / image_contrast / "
                "image_saturation / image_crop_scale): augmented views never hit a feature cache; set "
                "--vlm_cache_dir='' to encode every step, or turn the image augmentation off "
                "(--data.augment.image_brightness=0 --data.augment.image_contrast=0 "
                "--data.augment.image_saturation=0 --data.augment.image_crop_scale=1)"
            )

    def _check_policy_matches_data(self) -> None:
        """The data pipeline must produce what the policy was configured for (same H, same cloud recipe)."""
        if self.policy is None or self.data is None:
            return
        for key in ("chunk_size", "point_cloud"):
            if not (hasattr(self.policy, key) and hasattr(self.data, key)):
                continue
            if key == "point_cloud" and getattr(self.data, "use_points", True) is False:
                continue
            p, d = getattr(self.policy, key), getattr(self.data, key)
            if d is not None and p != d:  # None: taken from the policy (DataConfig.resolve)
                raise ValueError(
                    f"policy.{key} ({p!r}) differs from data.{key} ({d!r}); the policy must be trained on the "
                    f"data it will see at inference: set both --policy.{key}=... and --data.{key}=..."
                )

    @property
    def run_dir(self) -> Path:
        """Where checkpoints and logs go: ``output_dir`` or ``outputs/<name>``."""
        return Path(self.output_dir) if self.output_dir else Path("outputs") / self.name

    @property
    def vlm_cache_path(self) -> Path | None:
        """The VLM feature cache directory: ``vlm_cache_dir`` with ``{run_dir}`` replaced; None when off.

        The cache is keyed by the backbone's identity and each frame's content, so one directory may
        be shared by runs on other data or tasks; a relative path is relative to the working directory.
        """
        if not self.vlm_cache_dir:
            return None
        return Path(self.vlm_cache_dir.replace("{run_dir}", str(self.run_dir)))

    def per_process_batch_size(self, world_size: int) -> int:
        """Samples one process puts through the model per micro-step."""
        denom = world_size * self.grad_accum_steps
        if self.global_batch_size % denom:
            raise ValueError(
                f"global_batch_size {self.global_batch_size} is not divisible by world_size ({world_size}) x "
                f"grad_accum_steps ({self.grad_accum_steps}); choose a global batch that is a multiple of "
                f"{denom} (--global_batch_size) or change the number of processes"
            )
        return self.global_batch_size // denom


# Fields that may change between an interrupted run and its resumption without changing
# what is being optimised (the run is longer, logs more often, writes elsewhere, ...).
RESUMABLE_CHANGES = frozenset(
    {
        "steps",
        "num_workers",
        "num_threads",
        "log_every",
        "ckpt_every",
        "eval_every",
        "keep_last_n",
        "output_dir",
        "logger",
        "wandb_project",
        "cpu",
        "vlm_cache_dir",
        "gradient_checkpointing",
        "find_unused_parameters",
        "dist_timeout_s",
        "init_from",  # only the first start reads it; a resumed run continues from its own checkpoint
        "init_reinit",
    }
)


def canonical_train_dict(cfg_dict: dict[str, Any]) -> dict[str, Any]:
    """A serialised :class:`TrainConfig` in today's form, whichever pointact version wrote it
    (``_type`` tags, fields added or removed since: :mod:`pointact.config_io`), for comparisons."""
    try:
        return to_dict(from_dict(TrainConfig, cfg_dict, where="train_config"))
    except ValueError:  # a policy config outside the registry (a duck-typed test policy): compare as written
        return strip_legacy_tags(cfg_dict)


#: Nested fields that cannot change a training result (a cache of identical samples).
RUNTIME_ONLY_FIELDS = (("data", "frame_cache_mb"),)


def result_fields(cfg_dict: dict[str, Any]) -> dict[str, Any]:
    """A serialised :class:`TrainConfig` in today's form (:func:`canonical_train_dict`) without the
    :data:`RUNTIME_ONLY_FIELDS`: two runs whose ``result_fields`` agree train the same policy."""
    out = canonical_train_dict(cfg_dict)
    for section, name in RUNTIME_ONLY_FIELDS:
        if isinstance(out.get(section), dict):
            out[section] = {k: v for k, v in out[section].items() if k != name}
    return out


def config_fingerprint(cfg_dict: dict[str, Any]) -> dict[str, Any]:
    """The part of a serialised :class:`TrainConfig` a resumed run must share with its checkpoint
    (:func:`result_fields` without the run-length and logging fields of :data:`RESUMABLE_CHANGES`)."""
    return {k: v for k, v in result_fields(cfg_dict).items() if k not in RESUMABLE_CHANGES}


def diff_dicts(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Human-readable differences between two JSON-like values, as ``field: a != b`` lines."""
    if isinstance(a, dict) and isinstance(b, dict):
        lines: list[str] = []
        for key in sorted(set(a) | set(b)):
            name = f"{prefix}.{key}" if prefix else str(key)
            if key not in a:
                lines.append(f"{name}: <absent> != {b[key]!r}")
            elif key not in b:
                lines.append(f"{name}: {a[key]!r} != <absent>")
            else:
                lines.extend(diff_dicts(a[key], b[key], name))
        return lines
    return [] if a == b else [f"{prefix or '<root>'}: {a!r} != {b!r}"]


def training_store(checkpoint: str | Path) -> Path | None:
    """The episode store a checkpoint was trained on: ``data.root`` of the ``train_config.json`` in
    ``checkpoint``, as written, else (a relative root, the run evaluated from another working
    directory) under the first parent directory of the checkpoint that holds it; ``None`` without a
    ``train_config.json``, a ``data.root``, or such a directory."""
    import json

    cfg_file = Path(checkpoint) / "train_config.json"
    if not cfg_file.is_file():
        return None
    root = (json.loads(cfg_file.read_text()).get("data") or {}).get("root")
    if not root:
        return None
    if Path(root).is_dir():
        return Path(root)
    if Path(root).is_absolute():
        return None
    return next((d / root for d in Path(checkpoint).resolve().parents if (d / root).is_dir()), None)
