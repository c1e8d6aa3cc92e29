"""Meta-World 3.1.1 (MuJoCo): the adapter (:mod:`.env`), its scripted-expert collection
(:mod:`.collect`), its keyframe rule (:mod:`.keyframes`) and its keypoint executor (:mod:`.executor`).

Importing this package registers the ``metaworld`` environment (:func:`pointact.envs.base.register_env`,
with :data:`METAWORLD_PROTOCOL` and the Meta-World runner :func:`pointact.eval.metaworld.run_metaworld`)
and needs no simulator; :class:`MetaWorldEnv` imports Meta-World when constructed.
"""

from pointact.envs.base import register_env
from pointact.envs.metaworld.env import (
    DEMO_TASKS,
    EVAL_SEED_BASE,
    FIXED_CAMERAS,
    METAWORLD_FPS,
    METAWORLD_PROTOCOL,
    OBJECT_LABELS,
    TASK_INSTRUCTIONS,
    TRAIN_SEED_BASE,
    WORKSPACE_MAX_M,
    WORKSPACE_MIN_M,
    WORKSPACE_MIN_TABLE_FIT_M,
    MetaWorldEnv,
    MetaWorldEnvConfig,
    all_task_names,
    canonical_task_name,
    make_metaworld_env,
    metaworld_point_cloud_config,
)

__all__ = [
    "DEMO_TASKS",
    "EVAL_SEED_BASE",
    "FIXED_CAMERAS",
    "METAWORLD_FPS",
    "METAWORLD_PROTOCOL",
    "OBJECT_LABELS",
    "TASK_INSTRUCTIONS",
    "TRAIN_SEED_BASE",
    "WORKSPACE_MAX_M",
    "WORKSPACE_MIN_M",
    "WORKSPACE_MIN_TABLE_FIT_M",
    "MetaWorldEnv",
    "MetaWorldEnvConfig",
    "all_task_names",
    "canonical_task_name",
    "make_metaworld_env",
    "metaworld_point_cloud_config",
]

register_env("metaworld", make_metaworld_env, tasks=DEMO_TASKS, protocol=METAWORLD_PROTOCOL,
             runner="pointact.eval.metaworld:run_metaworld")
