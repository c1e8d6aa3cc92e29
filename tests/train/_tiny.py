"""A tiny real policy and in-memory dataset honouring the policy/batch contracts of docs/architecture.md.

Used by the training tests to exercise the loop independently of the full PointACT stack:
the policy has dropout (RNG-dependent), the dataset has random augmentation (RNG-dependent),
so exact resume really depends on restoring RNG states and the data position.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn


@dataclass
class TinyPolicyConfig:
    state_dim: int = 4
    action_dim: int = 3
    chunk_size: int = 2
    hidden: int = 16
    dropout: float = 0.1

    def __post_init__(self) -> None:
        if self.hidden < 1:
            raise ValueError(f"hidden must be >= 1, got {self.hidden}")


class TinyPolicy(nn.Module):
    """Mean-pooled point features + state -> MLP -> action chunk (B, H, A); masked L2 loss.

    Written outside ``pointact.policy.Policy``: it has the members of ``pointact.train.protocol.TrainablePolicy``.
    """

    uses_feat_stats = False

    def __init__(self, config: TinyPolicyConfig):
        super().__init__()
        self.config = config
        c = config
        self.point_proj = nn.Linear(6, c.hidden)
        self.mlp = nn.Sequential(
            nn.Linear(c.hidden + c.state_dim, c.hidden),
            nn.GELU(),
            nn.Dropout(c.dropout),
            nn.Linear(c.hidden, c.chunk_size * c.action_dim),
        )
        self.register_buffer("action_scale", torch.ones(c.action_dim))

    def set_norm_stats(self, stats: dict) -> None:
        self.action_scale.copy_(torch.as_tensor(stats["action"].std).clamp_min(1e-3))

    def gradient_checkpointing_enable(self) -> None:
        raise ValueError("TinyPolicy does not support gradient checkpointing; set --gradient_checkpointing=false")

    def attach_vlm_feature_cache(self, root) -> None:
        raise ValueError("TinyPolicy has no VLM; unset --vlm_cache_dir")

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        feat = self.point_proj(batch["feat"])  # (N_total, hidden)
        offset = batch["offset"]  # (B,)
        counts = torch.diff(offset, prepend=offset.new_zeros(1))
        seg = torch.repeat_interleave(torch.arange(len(offset), device=feat.device), counts)
        pooled = torch.zeros(len(offset), feat.shape[1], device=feat.device, dtype=feat.dtype)
        pooled = pooled.index_add(0, seg, feat) / counts.clamp_min(1)[:, None].to(feat.dtype)
        out = self.mlp(torch.cat([pooled, batch["state"].to(feat.dtype)], dim=-1))
        pred = out.view(-1, self.config.chunk_size, self.config.action_dim)  # (B, H, A)
        target = batch["action"] / self.action_scale
        valid = (~batch["action_is_pad"]).to(pred.dtype)[..., None]  # (B, H, 1)
        err = (pred.float() - target) ** 2 * valid
        l2 = err.sum() / (valid.sum() * self.config.action_dim).clamp_min(1)
        l1 = ((pred.float() - target).abs() * valid).sum() / (valid.sum() * self.config.action_dim).clamp_min(1)
        return l2, {"l2": l2.detach(), "l1": l1.detach()}

    def save_pretrained(self, path: str | Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        (path / "config.json").write_text(json.dumps({"type": "tiny", **asdict(self.config)}))
        save_file({k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}, str(path / "model.safetensors"))

    def load_checkpoint_weights(self, path: str | Path) -> None:
        from pointact.policy.base import read_checkpoint_weights

        try:
            self.load_state_dict(read_checkpoint_weights(path))
        except RuntimeError as exc:  # strict load: missing / unexpected / other shapes
            raise ValueError(f"checkpoint {path} does not fit this TinyPolicy: {exc}") from exc

    @classmethod
    def from_pretrained(cls, path: str | Path) -> TinyPolicy:
        path = Path(path)
        cfg = json.loads((path / "config.json").read_text())
        cfg.pop("type")
        policy = cls(TinyPolicyConfig(**cfg))
        policy.load_checkpoint_weights(path)
        return policy


class TinyDataset:
    """``n`` samples of the raw-sample contract (points + state + action chunk), randomly jittered on access."""

    def __init__(self, n: int = 24, cfg: TinyPolicyConfig | None = None, seed: int = 0, pad_every: int = 3):
        cfg = cfg or TinyPolicyConfig()
        self.pad_every = pad_every  # every pad_every-th sample has its last chunk step padded; 0 = none
        rng = np.random.default_rng(seed)
        self.cfg = cfg
        self.points = [rng.normal(size=(int(rng.integers(5, 12)), 6)).astype(np.float32) for _ in range(n)]
        self.state = rng.normal(size=(n, cfg.state_dim)).astype(np.float32)
        w = rng.normal(size=(cfg.state_dim, cfg.chunk_size * cfg.action_dim)).astype(np.float32)
        self.action = (self.state @ w).reshape(n, cfg.chunk_size, cfg.action_dim).astype(np.float32)

    def __len__(self) -> int:
        return len(self.state)

    def __getitem__(self, i: int) -> dict:
        jitter = np.random.normal(scale=0.01, size=self.points[i].shape).astype(np.float32)  # global RNG
        pad = np.zeros(self.cfg.chunk_size, dtype=bool)
        pad[self.cfg.chunk_size - 1 :] = self.pad_every > 0 and i % self.pad_every == 0
        return {"points": self.points[i] + jitter, "state": self.state[i], "action": self.action[i], "action_is_pad": pad}


def tiny_collate(samples: list[dict]) -> dict:
    counts = torch.tensor([len(s["points"]) for s in samples])
    feat = torch.from_numpy(np.concatenate([s["points"] for s in samples]))
    return {
        "coord": feat[:, :3].contiguous(),
        "feat": feat,
        "offset": torch.cumsum(counts, 0),
        "state": torch.from_numpy(np.stack([s["state"] for s in samples])),
        "action": torch.from_numpy(np.stack([s["action"] for s in samples])),
        "action_is_pad": torch.from_numpy(np.stack([s["action_is_pad"] for s in samples])),
    }


def tiny_train_config(tmp: Path, **kw):
    from pointact.train.config import ScheduleConfig, TrainConfig

    defaults = dict(
        name="tiny",
        policy=TinyPolicyConfig(),
        steps=6,
        global_batch_size=4,
        num_workers=0,
        log_every=1,
        ckpt_every=3,
        keep_last_n=2,
        logger="none",
        mixed_precision="no",
        cpu=True,
        output_dir=str(tmp),
        schedule=ScheduleConfig(warmup_steps=2),
    )
    defaults.update(kw)
    return TrainConfig(**defaults)


def state_dict_of(policy: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


def ddp_train_config(tmp: Path, grad_accum_steps: int = 1):
    """The run compared across process counts: no dropout, no padding, a large lr so weights move."""
    from pointact.train.config import OptimConfig

    return tiny_train_config(
        tmp,
        policy=TinyPolicyConfig(dropout=0.0),
        optim=OptimConfig(lr=1e-2),
        steps=4,
        global_batch_size=8,
        grad_accum_steps=grad_accum_steps,
        ckpt_every=2,
    )


def pointact_ddp_overrides(grad_accum_steps: int = 1) -> dict:
    """Settings of the real-PointACT DDP comparison: no model-side randomness (dropout, shuffled
    serialisation orders: drawn per process); H = 4, so episode ends give padded chunk steps (the trainer
    weights each micro-batch by its valid steps: the same loss as one process, see test_ddp_gradients.py)."""
    return dict(chunk=4, dropout=0.0, shuffle_orders=False, steps=2, global_batch_size=4, grad_accum_steps=grad_accum_steps, ckpt_every=2,
                mixed_precision="no", find_unused_parameters=True)


class RecordingDataset(TinyDataset):
    """A :class:`TinyDataset` that records the indices it serves (in this process: ``num_workers=0``)."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.seen: list[int] = []

    def __getitem__(self, i: int) -> dict:
        self.seen.append(int(i))
        return super().__getitem__(i)


def grad_train_config(tmp: Path, *, grad_accum_steps: int = 1, dropout: float = 0.0, steps: int = 1, **kw):
    """The gradient-level comparison: padded chunks (``TinyDataset(pad_every=3)``), no clipping (the optimiser
    sees the raw gradient), a constant lr (a run may be split and extended), global batch 12."""
    from pointact.train.config import OptimConfig, ScheduleConfig

    return tiny_train_config(
        tmp,
        policy=TinyPolicyConfig(dropout=dropout),
        optim=OptimConfig(lr=1e-2, grad_clip_norm=0.0),
        schedule=ScheduleConfig(warmup_steps=0, decay="constant"),
        steps=steps,
        global_batch_size=12,
        grad_accum_steps=grad_accum_steps,
        ckpt_every=2,
        **kw,
    )


GRAD_CASES = [(accum, dropout) for accum in (1, 2) for dropout in (0.0, 0.3)]
"""(grad_accum_steps, dropout) of the gradient-level DDP comparison."""


class GradientRecorder:
    """Records, by parameter name, the gradients every optimiser step sees (a global optimiser step pre-hook)."""

    def __init__(self, policy: nn.Module):
        self.names = {id(p): n for n, p in policy.named_parameters()}
        self.steps: list[dict[str, torch.Tensor]] = []

    def _hook(self, optimizer, args, kwargs):
        grads = {}
        for group in optimizer.param_groups:
            for p in group["params"]:
                if id(p) in self.names and p.grad is not None:
                    grads[self.names[id(p)]] = p.grad.detach().clone()
        self.steps.append(grads)

    def __enter__(self) -> GradientRecorder:
        from torch.optim.optimizer import register_optimizer_step_pre_hook

        self._handle = register_optimizer_step_pre_hook(self._hook)
        return self

    def __exit__(self, *exc) -> None:
        self._handle.remove()


def train_recording_gradients(cfg, dataset=None, init_seed: int = 0):
    """``train(cfg)`` on the tiny policy (initialised from ``init_seed``); returns (result, gradients per step)."""
    from pointact.train.trainer import train

    torch.manual_seed(init_seed)
    policy = TinyPolicy(cfg.policy)
    with GradientRecorder(policy) as rec:
        result = train(cfg, policy=policy, dataset=dataset or TinyDataset(pad_every=3), collate_fn=tiny_collate,
                       progress=False)
    return result, rec.steps


def absolute_pythonpath() -> str:
    """``PYTHONPATH`` with relative entries made absolute, for subprocesses started in another directory
    (``PYTHONPATH=src`` would otherwise silently fall back to the installed package)."""
    import os

    return os.pathsep.join(os.path.abspath(p) for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p)


def kill_config(tmp: Path, **kw):
    """The run killed mid-checkpoint by test_resume_kill.py: 6 steps, checkpoints at 3 and 6, lr 1e-2."""
    from pointact.train.config import OptimConfig

    return tiny_train_config(tmp, optim=OptimConfig(lr=1e-2), **kw)
