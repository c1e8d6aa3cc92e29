"""RLBench: a reader of raw demonstrations, keyframe discovery, the store importer, the live task
env and its planner executor.

Importing this package registers the ``rlbench`` environment (:func:`pointact.envs.base.register_env`,
with :data:`RLBENCH_PROTOCOL` and the runner :func:`pointact.eval.rlbench.run_rlbench`). None of
it needs RLBench / CoppeliaSim (pickles are read with a restricted unpickler) until a live task
is made.
"""

from pointact.envs.base import register_env
from pointact.envs.rlbench.env import RLBENCH_PROTOCOL, make_rlbench_env
from pointact.envs.rlbench.importer import (
    HYBRIDVLA_TASKS,
    WORKSPACE_MAX_M,
    WORKSPACE_MIN_M,
    import_rlbench,
    mask_depth_to_box,
    rlbench_point_cloud_config,
)
from pointact.envs.rlbench.keyframes import discover_keyframes, next_keyframe_index
from pointact.envs.rlbench.reader import (
    CAMERAS,
    DEPTH_SCALE,
    Demo,
    Observation,
    RLBenchEpisode,
    action_to_pose,
    camera_params,
    decode_depth_rgb,
    encode_depth_rgb,
    find_episodes,
    load_demo,
    load_episode,
    observation_state,
    observation_to_raw,
    pose_to_action,
    rlbench_camera_to_opencv,
)

__all__ = [
    "CAMERAS",
    "DEPTH_SCALE",
    "HYBRIDVLA_TASKS",
    "RLBENCH_PROTOCOL",
    "WORKSPACE_MAX_M",
    "WORKSPACE_MIN_M",
    "Demo",
    "Observation",
    "RLBenchEpisode",
    "action_to_pose",
    "camera_params",
    "decode_depth_rgb",
    "discover_keyframes",
    "encode_depth_rgb",
    "find_episodes",
    "import_rlbench",
    "load_demo",
    "load_episode",
    "make_rlbench_env",
    "mask_depth_to_box",
    "next_keyframe_index",
    "observation_state",
    "observation_to_raw",
    "pose_to_action",
    "rlbench_camera_to_opencv",
    "rlbench_point_cloud_config",
]

register_env("rlbench", make_rlbench_env, tasks=HYBRIDVLA_TASKS, protocol=RLBENCH_PROTOCOL,
             runner="pointact.eval.rlbench:run_rlbench")
