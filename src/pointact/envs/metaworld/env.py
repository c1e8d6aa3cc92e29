"""Meta-World 3.1.1 adapter: a gymnasium-style single-task environment with RGB-D cameras.

One :class:`MetaWorldEnv` wraps one Meta-World v3 task (any of the 50, e.g. ``"pick-place"``).
Every ``reset(seed=s)`` draws the object / goal positions from a generator seeded with ``s``,
so an episode is reproducible from ``(task, seed)`` alone; training and evaluation use
disjoint seed ranges (:data:`TRAIN_SEED_BASE`, :data:`EVAL_SEED_BASE`).

Observations follow the raw observation dict of ``docs/architecture.md``:

- ``images[cam]``  uint8 (H, W, 3), row 0 = top of the image (the upside-down ``corner*``
  cameras are rotated by 180° and their extrinsics rotated with them);
- ``depths[cam]``  float32 (H, W), metres along the OpenCV camera z axis;
- ``K_cam[cam]``   float32 (3, 3), ``f = 0.5 H / tan(fovy / 2)``, principal point at the centre
  (``(H - 1) / 2``: integer pixel coordinates are pixel centres);
- ``T_world_cam[cam]`` float32 (4, 4), camera (OpenCV: x right, y down, z forward) -> world;
- ``state``        float32 (4,): hand (end-effector) xyz in metres, world frame, and the
  gripper opening in [0, 1] (Meta-World's normalised finger distance). Object and goal
  positions are privileged and are *not* part of the state (the scripted experts read them
  from :attr:`MetaWorldEnv.expert_obs`);
- ``instruction``  str, one of several paraphrases of the task (:data:`TASK_INSTRUCTIONS`).

Actions are float32 (4,): xyz delta of the hand target in Meta-World units (one unit moves the
mocap by 1 cm), and the gripper effort (-1 open, +1 close), all clipped to [-1, 1].
"""

from __future__ import annotations

import atexit
import logging
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np

from pointact.envs.base import (
    EvalProtocol,
    check_action,
    default_headless_gl,
    make_fast_renderer,
    mujoco_extrinsics,
    mujoco_far_m,
    mujoco_intrinsics,
    render_mujoco_camera,
    render_mujoco_rgbd,
    render_mujoco_segmentation,
)
from pointact.registry import require_extra

logger = logging.getLogger(__name__)

# MuJoCo picks its OpenGL backend when it is first imported: headless EGL unless the user chose.
default_headless_gl()

#: Meta-World control rate: frame_skip 5 x 2.5 ms MuJoCo steps = 12.5 ms per action.
METAWORLD_FPS = 80.0
#: Seeds of training (expert) episodes start here; evaluation seeds never overlap them.
TRAIN_SEED_BASE = 0
#: Evaluation seeds start here (far above any training seed range).
EVAL_SEED_BASE = 1_000_000
#: The Meta-World benchmark protocol of ``pointact eval`` and ``pointact demo``: 20 episodes per
#: task on unseen seeds, 250 steps (Meta-World's own limit is 500; the experts need <= ~110 on the
#: demo tasks), 20 simulators in lockstep, the policy's own replanning horizon.
METAWORLD_PROTOCOL = EvalProtocol(episodes_per_task=20, max_steps=250, parallel_envs=20, first_seed=EVAL_SEED_BASE)

#: Meta-World workspace box (world frame, metres) for point-cloud cropping: the table top in
#: front of the robot, x within +-0.55, y from 0.30 up to 0.95 (just in front of the table's back
#: wall, y ~ 0.98-1.0), z from 1 cm above the table surface (z = 0) to 35 cm. That drops the
#: table, its rim and back wall, the floor, the background and the arm's upper links, and keeps
#: the objects and goals of the demo tasks (pick-place goals reach z = 0.30, plus the 3.5 cm goal
#: marker); ``benchmarks/cloud_objects.py`` measures how many points a cloud keeps on each object.
#: Tall fixtures of other tasks (window frames, the basketball hoop's top) are cut at 35 cm:
#: raise ``workspace_max`` for those.
WORKSPACE_MIN_M = (-0.55, 0.3, 0.01)
WORKSPACE_MAX_M = (0.55, 0.95, 0.35)
#: The workspace box's lower corner for clouds that remove the table by a plane fitted per camera
#: (``PointCloudConfig.table_plane``, :meth:`pointact.geometry.TablePlaneConfig.metaworld`): the
#: floor 3 cm *below* the table, so a camera whose pose error puts its table (and the objects on
#: it) up to 3 cm low keeps the bottoms of the objects; the plane removes the table itself:
#: ``metaworld_point_cloud_config(workspace_min=WORKSPACE_MIN_TABLE_FIT_M,
#: table_plane=TablePlaneConfig.metaworld())``.
WORKSPACE_MIN_TABLE_FIT_M = (-0.55, 0.3, -0.03)

#: The codes of :meth:`MetaWorldEnv.object_labels`: the task's manipulated object (the body
#: ``obj``: the puck of pick-place / push), the goal marker (site ``goal``), the gripper (the
#: ``hand`` body and its fingers), the table, anything else (arm, walls, other fixtures, other
#: sites), and pixels that hit nothing.
OBJECT_LABELS: tuple[str, ...] = ("object", "goal", "gripper", "table", "other", "none")

#: Cameras whose image MuJoCo renders upside-down (their ``up`` vector points down).
_FLIPPED_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})
#: Fixed cameras of the Meta-World scene (the gripper cameras move with the hand).
FIXED_CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview")

#: Natural-language paraphrases for every Meta-World v3 task (Meta-World itself has none).
TASK_INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "assembly": ("put the ring onto the peg", "pick up the nut and place it over the peg",
                 "assemble the ring on the peg"),
    "basketball": ("dunk the ball into the basket", "put the ball in the hoop",
                   "pick up the basketball and score"),
    "bin-picking": ("move the cube from one bin to the other", "pick the block out of the bin and drop it in the other bin",
                    "transfer the cube to the target bin"),
    "box-close": ("put the lid on the box", "close the box with its lid", "grab the lid and cover the box"),
    "button-press-topdown": ("press the button from the top", "push the button down",
                             "press down on the button"),
    "button-press-topdown-wall": ("press the button from the top behind the wall",
                                  "push the button down past the wall", "reach over the wall and press the button down"),
    "button-press": ("press the button", "push the button forward", "press the button on the box"),
    "button-press-wall": ("press the button behind the wall", "reach around the wall and press the button",
                          "push the button that is behind the wall"),
    "coffee-button": ("press the button on the coffee machine", "push the coffee machine button",
                      "start the coffee machine"),
    "coffee-pull": ("pull the mug away from the coffee machine", "take the mug out of the coffee machine",
                    "slide the cup back from the machine"),
    "coffee-push": ("push the mug under the coffee machine", "slide the cup into the coffee machine",
                    "move the mug to the coffee machine"),
    "dial-turn": ("turn the dial", "rotate the dial", "spin the knob"),
    "disassemble": ("take the ring off the peg", "remove the nut from the peg", "pull the ring up off the peg"),
    "door-close": ("close the door", "push the door shut", "swing the door closed"),
    "door-lock": ("lock the door", "turn the door lock down", "rotate the lock to lock the door"),
    "door-open": ("open the door", "pull the door open", "swing the door open by its handle"),
    "door-unlock": ("unlock the door", "turn the door lock up", "rotate the lock to unlock the door"),
    "hand-insert": ("insert the hand into the hole", "put the gripper into the hole in the table",
                    "move the hand down into the hole"),
    "drawer-close": ("close the drawer", "push the drawer shut", "slide the drawer closed"),
    "drawer-open": ("open the drawer", "pull the drawer open", "slide the drawer out by its handle"),
    "faucet-open": ("open the faucet", "turn the faucet on", "rotate the tap handle to open it"),
    "faucet-close": ("close the faucet", "turn the faucet off", "rotate the tap handle to close it"),
    "hammer": ("hammer the nail into the wall", "pick up the hammer and drive in the nail",
               "use the hammer to hit the nail"),
    "handle-press-side": ("press the handle down from the side", "push the side handle down",
                          "press down on the handle from the side"),
    "handle-press": ("press the handle down", "push the handle down", "press down on the handle"),
    "handle-pull-side": ("pull the handle up from the side", "lift the side handle up",
                         "pull up on the handle from the side"),
    "handle-pull": ("pull the handle up", "lift the handle", "pull up on the handle"),
    "lever-pull": ("pull the lever up", "lift the lever", "raise the lever"),
    "pick-place-wall": ("pick up the puck and place it at the goal behind the wall",
                        "move the puck over the wall to the target", "grasp the puck and put it past the wall"),
    "pick-out-of-hole": ("pick the peg out of the hole", "lift the peg out of the hole",
                         "pull the peg up out of the hole"),
    "pick-place": ("pick up the puck and place it at the goal", "grasp the puck and move it to the target",
                   "put the puck at the goal position"),
    "plate-slide": ("slide the plate into the goal", "push the plate into the net",
                    "slide the plate forward into the goal"),
    "plate-slide-side": ("slide the plate sideways into the goal", "push the plate into the net from the side",
                         "slide the plate to the side into the goal"),
    "plate-slide-back": ("slide the plate back out of the goal", "pull the plate back out of the net",
                         "slide the plate backwards"),
    "plate-slide-back-side": ("slide the plate back out of the goal sideways", "pull the plate out of the net to the side",
                              "slide the plate back to the side"),
    "peg-insert-side": ("insert the peg into the hole from the side", "push the peg sideways into the hole",
                        "pick up the peg and insert it into the box"),
    "peg-unplug-side": ("unplug the peg from the side", "pull the peg out of the hole sideways",
                        "remove the peg from the socket"),
    "soccer": ("kick the ball into the goal", "push the soccer ball into the net", "score a goal with the ball"),
    "stick-push": ("use the stick to push the thermos", "grab the stick and push the bottle to the goal",
                   "push the thermos with the stick"),
    "stick-pull": ("use the stick to pull the thermos", "grab the stick and pull the bottle to the goal",
                   "pull the thermos with the stick"),
    "push": ("push the puck to the goal", "slide the puck to the target", "push the puck along the table to the goal"),
    "push-wall": ("push the puck past the wall to the goal", "slide the puck around the wall to the target",
                  "push the puck to the goal behind the wall"),
    "push-back": ("push the puck back to the goal", "slide the puck backwards to the target",
                  "pull the puck back to the goal"),
    "reach": ("reach the goal position", "move the gripper to the target", "reach for the goal"),
    "reach-wall": ("reach the goal behind the wall", "move the gripper over the wall to the target",
                   "reach past the wall to the goal"),
    "shelf-place": ("place the block on the shelf", "pick up the cube and put it on the shelf",
                    "put the block onto the shelf"),
    "sweep-into": ("sweep the puck into the hole", "push the puck into the hole in the table",
                   "sweep the block into the goal hole"),
    "sweep": ("sweep the puck off the table", "push the puck off the edge of the table",
              "sweep the block off the side"),
    "window-open": ("open the window", "slide the window open", "push the window to open it"),
    "window-close": ("close the window", "slide the window shut", "push the window to close it"),
}


def canonical_task_name(task: str) -> str:
    """``"pick-place"``, ``"pick-place-v3"`` or ``"PICK-PLACE-V3"`` -> ``"pick-place"``.

    Raises ValueError naming the closest valid tasks for an unknown name.
    """
    name = task.strip().lower()
    if name.endswith("-v3"):
        name = name[:-3]
    if name not in TASK_INSTRUCTIONS:
        import difflib

        close = difflib.get_close_matches(name, list(TASK_INSTRUCTIONS), n=3)
        raise ValueError(
            f"unknown Meta-World task {task!r}; valid names are the 50 v3 tasks "
            f"(e.g. 'pick-place', 'door-open'); did you mean {close}?"
        )
    return name


def all_task_names() -> list[str]:
    """The 50 Meta-World v3 task names, in Meta-World's order (without ``-v3``)."""
    return list(TASK_INSTRUCTIONS)


@dataclass
class MetaWorldEnvConfig:
    """How one Meta-World task is simulated and observed.

    Attributes:
        task: Meta-World v3 task name, with or without the ``-v3`` suffix.
        cameras: fixed cameras rendered each observation (subset of :data:`FIXED_CAMERAS`); the
            default pair sees the workspace from the front-right and from above.
        image_size: rendered images are ``(image_size, image_size)`` pixels.
        max_episode_steps: the episode is truncated after this many steps (Meta-World: 500).
        render_depth: also render depth (needed for point clouds).
        terminate_on_success: ``terminated`` becomes True at the first successful step.
        points: also put the world-frame point cloud ``points (N, 6)`` ([xyz, rgb in [0, 1]]) into
            each rendered observation, made by :func:`pointact.geometry.make_point_cloud` with
            :func:`metaworld_point_cloud_config` (training pipelines usually rebuild it from the
            depths with their own config instead).
        goal_marker_radius_m: radius of the (visual-only, collision-free) goal site sphere.
            Meta-World draws the goal of e.g. pick-place / push as a 2 cm sphere that is a few
            pixels wide at 128 px; a larger marker keeps the goal visible in images and point
            clouds. ``None`` keeps Meta-World's size. Physics and success are unaffected.
        sensor_noise: a depth-sensor model (:class:`pointact.geometry.sensor.SensorNoiseConfig`)
            applied to every rendered observation, an evaluation perturbation: new depth noise per
            frame, one camera-pose error per camera and episode, all drawn from the reset seed.
            ``None`` = perfect simulator depth.
    """

    task: str = "pick-place"
    cameras: tuple[str, ...] = ("corner4", "topview")
    image_size: int = 128
    max_episode_steps: int = 500
    render_depth: bool = True
    terminate_on_success: bool = True
    goal_marker_radius_m: float | None = 0.035
    points: bool = False
    sensor_noise: Any = None

    def __post_init__(self) -> None:
        from pointact.config_io import as_config
        from pointact.geometry.sensor import SensorNoiseConfig

        self.sensor_noise = as_config(SensorNoiseConfig, self.sensor_noise, "env.sensor_noise")
        self.task = canonical_task_name(self.task)
        self.cameras = tuple(self.cameras)
        if not self.cameras:
            raise ValueError("cameras must name at least one camera, e.g. ('corner4', 'corner2')")
        bad = [c for c in self.cameras if c not in FIXED_CAMERAS]
        if bad:
            raise ValueError(f"cameras {bad} are not fixed Meta-World cameras; choose from {FIXED_CAMERAS}")
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size must be in [16, 1024] pixels, got {self.image_size}")
        if not 1 <= self.max_episode_steps <= 500:
            raise ValueError(
                f"max_episode_steps must be in [1, 500] (Meta-World's own limit), got {self.max_episode_steps}"
            )
        if self.points and not self.render_depth:
            raise ValueError("points=True needs render_depth=True (clouds are made from depth)")
        if self.goal_marker_radius_m is not None and not 0.0 < self.goal_marker_radius_m <= 0.1:
            raise ValueError(
                f"goal_marker_radius_m must be in (0, 0.1] metres or None, got {self.goal_marker_radius_m}"
            )


def metaworld_point_cloud_config(**overrides: Any):
    """The :class:`pointact.geometry.PointCloudConfig` for Meta-World: workspace crop, 1 cm voxels.

    Defaults: crop to :data:`WORKSPACE_MIN_M` / :data:`WORKSPACE_MAX_M` (drops the table top,
    floor and walls), 1 cm voxels, at most 1024 points, ``feat = [xyz, rgb]``. Keyword
    arguments override any :class:`PointCloudConfig` field.
    """
    from pointact.geometry import PointCloudConfig

    kwargs: dict[str, Any] = {
        "workspace_min": WORKSPACE_MIN_M,
        "workspace_max": WORKSPACE_MAX_M,
        "voxel_size_m": 0.01,
        "max_points": 1024,
        "sampling": "random",
        "features": "xyz_rgb",
    }
    kwargs.update(overrides)
    return PointCloudConfig(**kwargs)


#: Open environments, closed at interpreter exit while EGL is still alive (else MuJoCo's
#: renderer finalizers raise noisy EGL errors during shutdown).
_OPEN_ENVS: weakref.WeakSet = weakref.WeakSet()
_ATEXIT_REGISTERED: list[bool] = []


def _close_open_envs() -> None:
    for env in list(_OPEN_ENVS):
        env.close()


def _track(env: MetaWorldEnv) -> None:
    # registered after MuJoCo's own EGL atexit hook, so (LIFO) it runs before the display goes away
    if not _ATEXIT_REGISTERED:
        atexit.register(_close_open_envs)
        _ATEXIT_REGISTERED.append(True)
    _OPEN_ENVS.add(env)


def _require_metaworld():
    require_extra("metaworld", "sim", "Meta-World")
    return require_extra("mujoco", "sim", "Meta-World (MuJoCo)")


class MetaWorldEnv:
    """One Meta-World v3 task with seeded object positions and RGB-D cameras (gymnasium-style).

    >>> env = MetaWorldEnv(MetaWorldEnvConfig(task="door-open"))
    >>> obs, info = env.reset(seed=3)
    >>> obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
    """

    action_dim = 4
    state_dim = 4

    def __init__(self, cfg: MetaWorldEnvConfig | None = None, **overrides: Any) -> None:
        if cfg is None:
            cfg = MetaWorldEnvConfig(**overrides)
        elif overrides:
            raise ValueError("pass either a MetaWorldEnvConfig or keyword overrides, not both")
        self.cfg = cfg
        mujoco = _require_metaworld()
        self._mujoco = mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        env_cls = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{cfg.task}-v3-goal-observable"]
        self._env = env_cls(seed=0)
        self._env.max_path_length = cfg.max_episode_steps
        model = self._env.model
        goal_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
        if cfg.goal_marker_radius_m is not None and goal_id >= 0:
            model.site_size[goal_id, 0] = cfg.goal_marker_radius_m
        self._renderer = make_fast_renderer(mujoco, model, cfg.image_size, cfg.image_size)
        self._far_m = mujoco_far_m(model)
        self._cam_ids = {c: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in cfg.cameras}
        self._K = {c: mujoco_intrinsics(float(model.cam_fovy[self._cam_ids[c]]), cfg.image_size, cfg.image_size)
                   for c in cfg.cameras}
        self._expert_obs = np.zeros(39)
        self.instruction = TASK_INSTRUCTIONS[cfg.task][0]
        self.seed: int | None = None
        self._steps = 0
        self._pc_cfg = metaworld_point_cloud_config() if cfg.points else None
        self._noise_rng: np.random.Generator | None = None
        self._pose_errors: dict[str, np.ndarray] = {}
        self._geom_label: np.ndarray | None = None  # geom id -> OBJECT_LABELS code, built on first use
        self._goal_site = -1
        self._closed = False
        _track(self)

    # ------------------------------------------------------------------ camera model
    def intrinsics(self, cam: str) -> np.ndarray:
        """``K_cam`` (3, 3) float32 of ``cam`` at ``image_size`` (the ``K_cam`` of its observations)."""
        return self._K[cam].copy()

    def camera_extrinsics(self, cam: str) -> np.ndarray:
        """``T_world_cam`` (4, 4) float32 of the *delivered* image of ``cam`` (OpenCV camera).

        MuJoCo cameras look along -z with y up: ``R_world_cv = xmat @ diag(1, -1, -1)``. Images of
        the upside-down cameras are rotated by 180° about the optical axis, so their x and y axes
        flip as well: ``R_world_cv = xmat @ diag(-1, 1, -1)``.
        """
        return mujoco_extrinsics(self._env.data, self._cam_ids[cam], rotated_180=cam in _FLIPPED_CAMERAS)

    # ------------------------------------------------------------------ gymnasium API
    @property
    def expert_obs(self) -> np.ndarray:
        """Meta-World's privileged 39-D observation (hand, objects, goal) for the scripted experts."""
        return self._expert_obs

    @property
    def task(self) -> str:
        return self.cfg.task

    def hand_position(self) -> np.ndarray:
        """End-effector (hand) position, float64 (3,), world frame, metres."""
        return np.asarray(self._env.tcp_center, dtype=np.float64).copy()

    def hand_workspace(self) -> tuple[np.ndarray, np.ndarray]:
        """The box (world frame, metres, float64 ``(3,)`` low and high) the hand can be moved in:
        Meta-World clamps its mocap target to it."""
        return np.asarray(self._env.mocap_low, np.float64).copy(), np.asarray(self._env.mocap_high, np.float64).copy()

    def keypoint_executor(self, cfg=None):
        """A :class:`pointact.envs.metaworld.executor.MetaWorldExecutor` on this hand's workspace (keyframe control)."""
        from pointact.envs.metaworld.executor import MetaWorldExecutor

        return MetaWorldExecutor(self.hand_workspace(), cfg)

    def gripper_opening(self) -> float:
        """Measured gripper opening in [0, 1] (``state[3]``)."""
        return float(self._expert_obs[3])

    def reset(self, seed: int | None = None, *, instruction_index: int | None = None,
              render: bool = True) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start an episode whose object / goal positions are drawn from ``seed``.

        ``instruction_index`` picks the paraphrase (default: drawn from the same seed).
        Returns ``(obs, info)`` with ``info = {"seed", "task", "instruction"}``.
        """
        if seed is None:
            seed = int(np.random.default_rng().integers(0, 2**31 - 1))
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        env = self._env
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.seed(int(seed))
        expert_obs, _ = env.reset()
        # Meta-World moves the goal site in the model at reset; refresh the derived positions so
        # the first frame draws the marker where this episode's goal is.
        for site in env._target_site_config:
            env._set_pos_site(*site)
        self._mujoco.mj_forward(env.model, env.data)
        self._expert_obs = expert_obs
        self.seed = int(seed)
        self._steps = 0
        if self.cfg.sensor_noise is not None and not self.cfg.sensor_noise.is_off:
            from pointact.geometry.sensor import random_pose_error

            self._noise_rng = np.random.default_rng([int(seed), 0x5E4502])
            self._pose_errors = {c: random_pose_error(self.cfg.sensor_noise, self._noise_rng) for c in self.cfg.cameras}
        paraphrases = TASK_INSTRUCTIONS[self.cfg.task]
        if instruction_index is None:
            instruction_index = int(np.random.default_rng(seed).integers(len(paraphrases)))
        self.instruction = paraphrases[instruction_index % len(paraphrases)]
        info = {"seed": self.seed, "task": self.cfg.task, "instruction": self.instruction}
        return self.observe(render), info

    def step(self, action: np.ndarray, *, render: bool = True
             ) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Apply a 4-D action; ``render=False`` skips the cameras (obs has state + instruction only).

        Returns ``(obs, reward, terminated, truncated, info)``; ``info["success"]`` is a bool.
        """
        action = check_action(action, 4, "Meta-World: dx, dy, dz, gripper")
        if self.seed is None:
            raise ValueError("call reset() before step()")
        action = np.clip(action, -1.0, 1.0)
        expert_obs, reward, _, truncated, info = self._env.step(action)
        self._expert_obs = expert_obs
        self._steps += 1
        success = bool(info.get("success", 0.0) > 0.5)
        info = {**info, "success": success}
        terminated = success and self.cfg.terminate_on_success
        truncated = bool(truncated) or self._steps >= self.cfg.max_episode_steps
        return self.observe(render), float(reward), terminated, truncated, info

    def render_rgb(self, cam: str | None = None) -> np.ndarray:
        """One RGB frame (H, W, 3) uint8 of ``cam`` (default: the first configured camera)."""
        cam = cam or self.cfg.cameras[0]
        if cam not in self._cam_ids:
            raise ValueError(f"camera {cam!r} is not configured; configured: {self.cfg.cameras}")
        return self._render(cam, depth=False)

    def render_segmentation(self, cam: str) -> np.ndarray:
        """Object ids of ``cam``'s pixels, int32 ``(H, W, 2)`` ``[id, mjtObj type]`` (``-1`` = nothing),
        aligned with the delivered image and depth (:func:`pointact.envs.base.render_mujoco_segmentation`)."""
        if cam not in self._cam_ids:
            raise ValueError(f"camera {cam!r} is not configured; configured: {self.cfg.cameras}")
        return render_mujoco_segmentation(self._renderer, self._env.data, self._cam_ids[cam],
                                          rotated_180=cam in _FLIPPED_CAMERAS)

    def object_labels(self, cam: str) -> np.ndarray:
        """Which scene object each pixel of ``cam`` shows: int8 ``(H, W)`` codes of :data:`OBJECT_LABELS`
        (the task's manipulated object, the goal marker, the gripper, the table, anything else, nothing)."""
        mujoco, model = self._mujoco, self._env.model
        if self._geom_label is None:
            body_label = np.full(model.nbody, OBJECT_LABELS.index("other"), np.int8)
            for b in range(model.nbody):
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or ""
                root = b
                while root and (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, root) or "") != "hand":
                    root = int(model.body_parentid[root])
                if root:
                    body_label[b] = OBJECT_LABELS.index("gripper")
                elif name == "obj":
                    body_label[b] = OBJECT_LABELS.index("object")
                elif name == "tablelink":
                    body_label[b] = OBJECT_LABELS.index("table")
            self._geom_label = body_label[model.geom_bodyid]
            self._goal_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
        seg = self.render_segmentation(cam)
        ids, types = seg[..., 0], seg[..., 1]
        out = np.full(ids.shape, OBJECT_LABELS.index("none"), np.int8)
        geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        out[geom] = self._geom_label[ids[geom]]
        site = (types == int(mujoco.mjtObj.mjOBJ_SITE)) & (ids >= 0)
        out[site] = OBJECT_LABELS.index("other")
        out[site & (ids == self._goal_site)] = OBJECT_LABELS.index("goal")
        return out

    def close(self) -> None:
        """Free the renderer's GL context and the simulator (idempotent)."""
        if self._closed:
            return
        self._closed = True
        _OPEN_ENVS.discard(self)
        self._renderer.close()
        self._env.close()

    # ------------------------------------------------------------------ internals
    def _render(self, cam: str, depth: bool) -> np.ndarray:
        return render_mujoco_camera(self._renderer, self._env.data, self._cam_ids[cam], self._far_m, depth=depth,
                                    rotated_180=cam in _FLIPPED_CAMERAS)

    def state(self) -> np.ndarray:
        """Proprioceptive state float32 (4,): hand xyz (m, world) and gripper opening in [0, 1]."""
        return self._expert_obs[:4].astype(np.float32)

    def observe(self, render: bool = True) -> dict[str, Any]:
        """The raw observation of the current state (``render=False``: state + instruction only)."""
        obs: dict[str, Any] = {"state": self.state(), "instruction": self.instruction}
        if not render:
            return obs
        if self.cfg.render_depth:  # one render pass per camera for both images (background depth: 0 = invalid)
            views = {c: render_mujoco_rgbd(self._renderer, self._env.data, self._cam_ids[c], self._far_m,
                                           rotated_180=c in _FLIPPED_CAMERAS) for c in self.cfg.cameras}
            obs["images"] = {c: rgb for c, (rgb, _) in views.items()}
            obs["depths"] = {c: depth for c, (_, depth) in views.items()}
        else:
            obs["images"] = {c: self._render(c, depth=False) for c in self.cfg.cameras}
        obs["K_cam"] = {c: self._K[c].copy() for c in self.cfg.cameras}
        obs["T_world_cam"] = {c: self.camera_extrinsics(c) for c in self.cfg.cameras}
        if self._noise_rng is not None:
            from pointact.geometry.sensor import apply_sensor_noise

            obs = apply_sensor_noise(obs, self.cfg.sensor_noise, self._noise_rng, self._pose_errors)
        if self._pc_cfg is not None:
            from pointact.geometry import make_point_cloud

            coord, feat = make_point_cloud(obs, self._pc_cfg)
            obs["points"] = np.concatenate([coord, feat[:, 3:6]], axis=1)
        return obs


#: The ``make demo`` suite: six tasks including the four the acceptance bar names.
DEMO_TASKS: tuple[str, ...] = (
    "pick-place", "door-open", "drawer-open", "push", "drawer-close", "button-press-topdown",
)


def make_metaworld_env(task: str) -> MetaWorldEnv:
    """The registered factory: ``task`` with the default :class:`MetaWorldEnvConfig` settings."""
    return MetaWorldEnv(MetaWorldEnvConfig(task=task))
