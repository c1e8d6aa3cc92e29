"""Fine-tuning from a trained policy checkpoint (``pointact train NAME --init_from CKPT``).

A policy trained on one embodiment (a benchmark's arm, its state and action layout) starts the
training of another: the **expert** (PointACT's point-action U-Net, GR00T(arch)'s DiT and point
encoder, the VLM projection) is copied bit for bit, the **frozen VLM** is the one the config
rebuilds (it must be the same model), and what depends on the embodiment starts afresh:

- ``state`` group: the state encoder (PointACT ``expert.state_mlp``, GR00T ``state_encoder``),
  re-initialised when ``state_dim`` or the state layout (``data.layout.state``) differs;
- ``action`` group: the action head and the chunk-position embeddings (PointACT ``head``,
  ``expert.chunk_embed``; GR00T ``action_in``, ``action_out``, ``pos_emb``), re-initialised when
  ``action_dim``, ``chunk_size``, the head or the action layout (``data.layout.action``) differs;
- normalisation (``state_normalizer``, ``action_normalizer``, ``feat_normalizer``): always the
  statistics of the fine-tuning data, which the trainer sets before this runs.

``TrainConfig.init_reinit`` forces groups to re-initialise (e.g. the same 7-D action with
another meaning). Checkpoint tensors that the new policy has no place for (the old head of
another head type) are dropped. What was kept, re-initialised or dropped, and why, is logged and
written to ``<run_dir>/init_from.json``. A checkpoint of another policy type, or whose expert
does not fit (other widths, depths, point features, VLM), is refused with the differing fields.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import nn

from pointact.config_io import from_dict, to_dict
from pointact.data.transforms import StateActionLayout
from pointact.train.config import diff_dicts

log = logging.getLogger(__name__)

__all__ = ["EMBODIMENT_GROUPS", "InitFromError", "InitReport", "check_init_from", "init_from_checkpoint"]

REPORT_NAME = "init_from.json"

#: policy_type -> group -> state-dict prefixes of the embodiment-dependent parts.
EMBODIMENT_GROUPS: dict[str, dict[str, tuple[str, ...]]] = {
    "pointact": {"state": ("expert.state_mlp.",), "action": ("head.", "expert.chunk_embed")},
    "gr00t": {"state": ("state_encoder.",), "action": ("action_in.", "action_out.", "pos_emb")},
}
_NORMALISERS = ("state_normalizer.", "action_normalizer.", "feat_normalizer.")
#: config fields of each group: a difference re-initialises the group.
_GROUP_FIELDS: dict[str, tuple[str, ...]] = {
    "state": ("state_dim",),
    "action": ("action_dim", "chunk_size", "head", "head_hidden", "head_layers", "classification"),
}
#: config fields that never make the expert incompatible (embodiment, normalisation, training switches).
_FREE_FIELDS = frozenset(
    {"state_dim", "action_dim", "chunk_size", "n_action_steps", "state_norm", "action_norm", "feat_norm",
     "head", "head_hidden", "head_layers", "classification", "loss", "point_cloud", "pretrained_ptv3_path",
     "gradient_checkpointing", "dropout", "validate_inputs", "num_inference_steps", "timestep_beta",
     "noise_seed"}
)  # fmt: skip
#: VLM fields that may differ (same model, another place or dtype).
_FREE_VLM_FIELDS = frozenset({"model_path", "dtype", "device", "attn_implementation"})


class InitFromError(ValueError):
    """``--init_from`` names a checkpoint that cannot start this policy (the message says what differs)."""


@dataclass
class InitReport:
    """What :func:`init_from_checkpoint` did, tensor by tensor (state-dict keys of the new policy).

    ``kept``: copied from the checkpoint; ``reinitialised``: key -> why it was not copied;
    ``dropped``: checkpoint key -> why it has no place in the new policy; ``groups``: the decision
    per embodiment group (``"kept"`` or the reason it was re-initialised).
    """

    source: str
    policy_type: str
    kept: list[str] = field(default_factory=list)
    reinitialised: dict[str, str] = field(default_factory=dict)
    dropped: dict[str, str] = field(default_factory=dict)
    groups: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source, "policy_type": self.policy_type, "groups": self.groups,
            "counts": {"kept": len(self.kept), "reinitialised": len(self.reinitialised), "dropped": len(self.dropped)},
            "kept": self.kept, "reinitialised": self.reinitialised, "dropped": self.dropped, "notes": self.notes,
        }  # fmt: skip

    def write(self, run_dir: str | Path) -> Path:
        path = Path(run_dir) / REPORT_NAME
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2))
        return path


def _read_json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _layout(train_config: dict[str, Any] | None, part: str) -> Any:
    """``data.layout.<part>`` of a serialised TrainConfig (in today's JSON form, whichever version wrote it),
    or None when unknown."""
    if not train_config:
        return None
    layout = (train_config.get("data") or {}).get("layout")
    if not isinstance(layout, dict):
        return None
    return to_dict(from_dict(StateActionLayout, layout))[part]


def _group_of(key: str, groups: dict[str, tuple[str, ...]]) -> str:
    if key.startswith(_NORMALISERS):
        return "normalisation"
    for name, prefixes in groups.items():
        if key.startswith(prefixes):
            return name
    return "expert"


def init_from_checkpoint(
    policy: nn.Module,
    directory: str | Path,
    *,
    train_config: dict[str, Any] | None = None,
    reinit: tuple[str, ...] = (),
) -> InitReport:
    """Copy the expert of the checkpoint ``directory`` into ``policy``; see the module docstring.

    Args:
        policy: the freshly built policy of the fine-tuning run (its normalisers already hold the
            fine-tuning data's statistics).
        directory: a ``save_pretrained`` / training checkpoint directory (``config.json`` +
            ``model.safetensors``; a ``train_config.json`` beside them gives the data layout).
        train_config: the fine-tuning run's serialised ``TrainConfig`` (its ``data.layout`` is
            compared with the checkpoint's); ``None`` compares dimensions only.
        reinit: groups to re-initialise whatever the comparison says (``"state"``, ``"action"``).

    Raises:
        InitFromError: not a checkpoint, another policy type, or an expert that does not fit.
    """
    from pointact.policy.base import VLM_PREFIX, read_checkpoint_weights

    d = Path(directory)
    src_cfg = _read_source_config(d)
    dst_cfg = policy.config.to_dict()
    groups = _embodiment_groups(d, src_cfg, dst_cfg, reinit)
    diffs, vlm_src, vlm_dst = _expert_config_diffs(src_cfg, dst_cfg)
    try:
        sd = read_checkpoint_weights(d)
    except ValueError as exc:
        raise InitFromError(f"--init_from {d}: {exc}") from exc
    own = policy.state_dict()
    frozen_vlm = VLM_PREFIX if getattr(policy, "vlm_frozen", False) else None  # its tensors are not copied
    _check_expert_fits(d, diffs, own, sd, groups, frozen_vlm)
    decisions = _decide_groups(d, src_cfg, dst_cfg, groups, own, sd, train_config, reinit)
    report, take = _plan_tensors(d, dst_cfg.get("policy_type"), groups, decisions, own, sd, frozen_vlm)
    if frozen_vlm is not None:
        report.groups["vlm"] = "frozen, rebuilt from policy.vlm (same model as the checkpoint's)"
        if vlm_src != vlm_dst:
            report.notes.append(f"vlm config differs only in {sorted(_FREE_VLM_FIELDS)} fields: "
                                + "; ".join(diff_dicts(vlm_src, vlm_dst, "policy.vlm")))
    policy.load_state_dict(take, strict=False)
    if hasattr(policy, "clear_low_precision_cache"):
        policy.clear_low_precision_cache()
    _log_report(d, report, decisions)
    return report


def check_init_from(directory: str | Path, policy_config: dict[str, Any]) -> None:
    """Refuse, before anything is trained, a checkpoint that cannot start a policy of ``policy_config``
    (a serialised policy config, ``PolicyConfig.to_dict()``): a missing directory, one that is not a
    policy checkpoint, another policy type, or an expert config that differs. Reads the checkpoint's
    ``config.json`` only; :func:`init_from_checkpoint` also compares the tensors when the run starts.

    Raises:
        InitFromError: the message says what differs and how to fix it.
    """
    d = Path(directory)
    src_cfg = _read_source_config(d)
    groups = _embodiment_groups(d, src_cfg, policy_config, ())
    diffs, _, _ = _expert_config_diffs(src_cfg, policy_config)
    _check_expert_fits(d, diffs, {}, {}, groups, None)


def _read_source_config(d: Path) -> dict[str, Any]:
    """The checkpoint's ``config.json``; refuses a directory that is not a policy checkpoint."""
    from pointact.policy.base import CONFIG_NAME, WEIGHTS_NAME

    if not d.is_dir():
        raise InitFromError(f"--init_from {d}: no such directory; pass a <run_dir>/checkpoints/<step or last> "
                            "directory of a finished training run")
    src_cfg = _read_json(d / CONFIG_NAME)
    if src_cfg is None or not (d / WEIGHTS_NAME).is_file():
        raise InitFromError(
            f"--init_from {d}: not a policy checkpoint (needs {CONFIG_NAME} and {WEIGHTS_NAME}); pass a "
            "<run_dir>/checkpoints/<step or last> directory or a save_pretrained one"
        )
    return src_cfg


def _embodiment_groups(d: Path, src_cfg: dict[str, Any], dst_cfg: dict[str, Any],
                       reinit: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    """The policy type's embodiment groups (:data:`EMBODIMENT_GROUPS`); refuses another policy type,
    a type without groups and an unknown ``reinit`` group."""
    src_type, dst_type = src_cfg.get("policy_type"), dst_cfg.get("policy_type")
    if src_type != dst_type:
        raise InitFromError(
            f"--init_from {d}: the checkpoint is a {src_type!r} policy, this experiment trains a {dst_type!r} "
            f"policy; fine-tune from a {dst_type!r} checkpoint, or pick an experiment of policy type {src_type!r}"
        )
    groups = EMBODIMENT_GROUPS.get(dst_type)
    if groups is None:
        raise InitFromError(f"--init_from does not know the embodiment parts of policy type {dst_type!r}; "
                            f"supported: {sorted(EMBODIMENT_GROUPS)}")
    for name in reinit:
        if name not in groups:
            raise InitFromError(f"init_reinit names unknown group {name!r}; choose from {sorted(groups)}")
    return groups


def _expert_config_diffs(src_cfg: dict[str, Any], dst_cfg: dict[str, Any]) -> tuple[list[str], Any, Any]:
    """``(differences, checkpoint vlm config, run vlm config)``: the config fields that shape the expert
    and the VLM it reads (the free fields left out) that differ between the checkpoint and the run."""
    expert_src = {k: v for k, v in src_cfg.items() if k not in _FREE_FIELDS and k != "vlm"}
    expert_dst = {k: v for k, v in dst_cfg.items() if k not in _FREE_FIELDS and k != "vlm"}
    diffs = diff_dicts(expert_src, expert_dst, "policy")
    vlm_src, vlm_dst = src_cfg.get("vlm"), dst_cfg.get("vlm")
    if isinstance(vlm_src, dict) and isinstance(vlm_dst, dict):
        diffs += diff_dicts({k: v for k, v in vlm_src.items() if k not in _FREE_VLM_FIELDS},
                            {k: v for k, v in vlm_dst.items() if k not in _FREE_VLM_FIELDS}, "policy.vlm")
    else:
        diffs += diff_dicts(vlm_src, vlm_dst, "policy.vlm")
    return diffs, vlm_src, vlm_dst


def _check_expert_fits(d: Path, diffs: list[str], own: dict[str, Any], sd: dict[str, Any],
                       groups: dict[str, tuple[str, ...]], frozen_vlm_prefix: str | None) -> None:
    """Refuse an expert whose config differs (``diffs``) or whose tensors are absent or of another shape
    (the frozen VLM's tensors, under ``frozen_vlm_prefix``, need not be in the checkpoint)."""
    missing = [k for k in own if k not in sd and _group_of(k, groups) == "expert"
               and not (frozen_vlm_prefix is not None and k.startswith(frozen_vlm_prefix))]
    wrong = [f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
             for k in own if k in sd and _group_of(k, groups) == "expert" and sd[k].shape != own[k].shape]
    if diffs or missing or wrong:
        lines = [*diffs[:12]]
        if missing:
            lines.append(f"{len(missing)} expert tensors absent from the checkpoint, e.g. {missing[:4]}")
        if wrong:
            lines.append(f"{len(wrong)} expert tensors of another shape, e.g. {wrong[:4]}")
        raise InitFromError(
            f"--init_from {d}: the checkpoint's expert does not fit this policy (checkpoint != this run):\n  "
            + "\n  ".join(lines)
            + "\nset these fields as in the checkpoint's config.json (e.g. --policy.ptv3...=...), or train from scratch"
        )


def _decide_groups(d: Path, src_cfg: dict[str, Any], dst_cfg: dict[str, Any], groups: dict[str, tuple[str, ...]],
                   own: dict[str, Any], sd: dict[str, Any], train_config: dict[str, Any] | None,
                   reinit: tuple[str, ...]) -> dict[str, str]:
    """Group -> ``"kept"`` or why it is re-initialised (its config fields, its data layout, ``reinit``,
    or its tensors' shapes differ)."""
    decisions: dict[str, str] = {}
    for name in groups:
        reasons = [f"{f}: {src_cfg.get(f)!r} -> {dst_cfg.get(f)!r}" for f in _GROUP_FIELDS[name]
                   if f in dst_cfg and src_cfg.get(f) != dst_cfg.get(f)]
        src_layout = _layout(_read_json(d / "train_config.json"), name)
        dst_layout = _layout(train_config, name)
        if src_layout is not None and dst_layout is not None and src_layout != dst_layout:
            reasons.append(f"data.layout.{name}: {src_layout} -> {dst_layout}")
        if name in reinit:
            reasons.append("requested by init_reinit")
        shapes = [k for k in own if _group_of(k, groups) == name and (k not in sd or sd[k].shape != own[k].shape)]
        if shapes and not reasons:
            reasons.append(f"tensor shapes differ ({shapes[0]})")
        decisions[name] = "; ".join(reasons) if reasons else "kept"
    return decisions


def _plan_tensors(d: Path, policy_type: str, groups: dict[str, tuple[str, ...]], decisions: dict[str, str],
                  own: dict[str, Any], sd: dict[str, Any],
                  frozen_vlm_prefix: str | None) -> tuple[InitReport, dict[str, Any]]:
    """``(report, tensors to copy)``: every tensor of the new policy kept or re-initialised, every
    checkpoint tensor without a place dropped (the frozen VLM's tensors are neither: it is rebuilt)."""
    report = InitReport(source=str(d.resolve()), policy_type=policy_type)
    take = {}
    for key in own:
        group = _group_of(key, groups)
        if frozen_vlm_prefix is not None and key.startswith(frozen_vlm_prefix):
            continue  # the frozen VLM is rebuilt from config.vlm (same model: checked above)
        if group == "normalisation":
            report.reinitialised[key] = "statistics of the fine-tuning data"
        elif group == "expert" or decisions[group] == "kept":
            take[key] = sd[key]
            report.kept.append(key)
        else:
            report.reinitialised[key] = f"{group}: {decisions[group]}"
    for key in sd:
        if key not in own:
            report.dropped[key] = f"no such tensor in the new policy ({_group_of(key, groups)} part)"
        elif key not in take and _group_of(key, groups) != "normalisation":
            report.dropped[key] = report.reinitialised[key]
    report.groups = {"expert": "kept", **decisions, "normalisation": "statistics of the fine-tuning data"}
    return report, take


def _log_report(d: Path, report: InitReport, decisions: dict[str, str]) -> None:
    log.info(
        "init_from %s: kept %d tensors (expert%s), re-initialised %d (%s), dropped %d",
        d, len(report.kept), "".join(f" + {g}" for g, v in decisions.items() if v == "kept"),
        len(report.reinitialised), "; ".join(f"{g}: {v}" for g, v in decisions.items() if v != "kept") or "normalisation",
        len(report.dropped),
    )  # fmt: skip
