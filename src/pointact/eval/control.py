"""How a loaded checkpoint drives an environment: the one place that chooses chunk or keyframe control.

A checkpoint with the point-anchored classification head predicts keyframe poses; it is run by a
:class:`pointact.eval.keyframe.KeyframeActor` (each pose executed by the environment's own keypoint
executor). Every other checkpoint predicts action chunks, executed through its own per-env chunk
queue (:class:`pointact.eval.rollout.ChunkActor`). :func:`checkpoint_control` makes that choice for
every benchmark runner (Meta-World, LIBERO, a registered environment) and says what the results
record about it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

__all__ = ["Control", "checkpoint_control", "is_keyframe_checkpoint"]


def is_keyframe_checkpoint(model: Any) -> bool:
    """A loaded checkpoint (``policy`` + ``processor``) with the classification (keyframe) head."""
    return getattr(getattr(getattr(model, "policy", None), "config", None), "head", None) == "classification"


@dataclass(frozen=True)
class Control:
    """The control of one checkpoint.

    Attributes:
        kind: ``"chunk"`` or ``"keyframe"``.
        make_actor: ``make_actor(model) -> Actor``, picklable (a ``partial`` of a module function),
            so worker processes build the same actor from their own copy of the checkpoint.
        label: the results' ``label``.
        results: keyword arguments of the results writer: ``n_action_steps`` (chunks) or
            ``control`` / ``max_keyframes`` (keyframes).
    """

    kind: str
    make_actor: Callable[[Any], Any]
    label: str
    results: dict[str, Any] = field(default_factory=dict)


def checkpoint_control(model: Any, *, n_action_steps: int | None = None, max_keyframes: int = 12) -> Control:
    """Chunk or keyframe control of a loaded checkpoint ``model``.

    ``n_action_steps``: actions executed per chunk (``None``: the checkpoint's); ``max_keyframes``:
    keypose predictions per episode under keyframe control.
    """
    if is_keyframe_checkpoint(model):
        from pointact.eval.keyframe import policy_keyframe_actor

        return Control("keyframe", partial(policy_keyframe_actor, max_keyframes=max_keyframes), "pointact-keyframe",
                       {"control": "keyframe", "max_keyframes": max_keyframes})
    from pointact.eval.rollout import ChunkActor

    n_exec = n_action_steps or model.processor.n_action_steps
    return Control("chunk", partial(ChunkActor, n_action_steps=n_exec), model.processor.policy_type,
                   {"n_action_steps": n_exec})
