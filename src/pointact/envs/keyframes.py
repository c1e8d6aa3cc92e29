"""The keyframes of an episode store: the stored ``extra/keyframe`` flags, or a simulator's own rule
(:mod:`pointact.envs.metaworld.keyframes`, :mod:`pointact.envs.libero.keyframes`) for a store
recorded without them. The keys are written by the collectors and importers of every simulator.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["KEYFRAME_FLAG_KEY", "KEYFRAME_POSE_KEY", "episode_keyframes", "store_keyframes"]

#: Store extras written at collect / import time: a keyframe flag (bool (1,)) and the keyframe pose (7,).
KEYFRAME_FLAG_KEY = "keyframe"
KEYFRAME_POSE_KEY = "keyframe_pose"


def _computed_keyframes(env: str):
    """The keyframe rule of an embedded simulator's store (``state``, ``action`` -> indices), or None."""
    if env == "metaworld":
        from pointact.envs.metaworld.keyframes import metaworld_keyframes

        return metaworld_keyframes
    if env == "libero":
        from pointact.envs.libero.keyframes import libero_keyframes

        return libero_keyframes
    return None


def episode_keyframes(episode: dict[str, Any], env: str = "metaworld") -> np.ndarray:
    """Keyframes of a stored episode (:meth:`pointact.data.store.EpisodeStore.episode`): the stored
    ``keyframe`` flags when present, else computed by ``env``'s rule (``metaworld`` / ``libero``)."""
    if KEYFRAME_FLAG_KEY in episode:
        return np.flatnonzero(np.asarray(episode[KEYFRAME_FLAG_KEY]).reshape(-1))
    rule = _computed_keyframes(env)
    if rule is None:
        raise ValueError(f"episodes of env {env!r} carry no stored keyframes and have no keyframe rule here; "
                         "store extra/keyframe flags with them (pointact.data.keyframes.keyframe_flags)")
    return np.asarray(rule(episode["state"], episode["action"]), np.int64)


def store_keyframes(store: Any) -> tuple[dict[int, np.ndarray], str] | None:
    """Keyframes of every episode of an episode store: ``({episode: indices}, source)``.

    ``source`` is ``"stored"`` (the ``extra/keyframe`` flags written at collect / import time) or
    ``"computed"`` (a Meta-World or LIBERO store without them: the env's rule run on its state and
    actions); ``None`` for other stores without stored keyframes.
    """
    stored = KEYFRAME_FLAG_KEY in store.extra_keys()
    env = store.metadata.env
    if not stored and _computed_keyframes(env) is None:
        return None
    out = {}
    for e in range(store.num_episodes):  # low-dim arrays only (cached)
        out[e] = episode_keyframes(store.episode(e), env)
    return out, "stored" if stored else "computed"
