"""The environment protocol every simulator adapter follows, the environment registry, and the
MuJoCo camera helpers shared by the Meta-World, LIBERO and SO-101 adapters.

An environment (:class:`Env`) is one task of one benchmark, gymnasium-style:

- ``reset(seed, render=...) -> (obs, info)``: a new episode whose initial layout is a function of
  ``seed`` alone (Meta-World: object / goal positions drawn from it; LIBERO: the index of the
  task's fixed init state); ``info`` holds at least ``seed``, ``task`` and ``instruction``;
- ``step(action, render=...) -> (obs, reward, terminated, truncated, info)`` with
  ``info["success"]`` a bool (the task's goal holds after this step), ``terminated`` True at
  success when the environment ends episodes there, ``truncated`` at its own step limit;
- ``observe(render=True) -> obs``: the observation of the current state. With ``render=False``
  ``reset``/``step``/``observe`` return only ``state`` and ``instruction`` (no camera work), so
  a rollout renders only when an actor reads the cameras;
- ``render_rgb(cam=None) -> uint8 (H, W, 3)``: a video frame; ``close()`` frees the simulator;
- attributes ``action_dim`` and ``instruction`` (the current episode's language).

Observations are the raw observation dict of ``docs/architecture.md`` that
:class:`pointact.data.processor.Preprocessor` consumes: ``images[cam]`` uint8 (H, W, 3) row 0 =
top, ``depths[cam]`` float32 (H, W) metres along the OpenCV z axis (0 = invalid), ``K_cam[cam]``
float32 (3, 3), ``T_world_cam[cam]`` float32 (4, 4) camera (OpenCV) -> world, ``state`` float32
(S,), ``instruction`` str.

:func:`register_env` makes an environment evaluable through ``pointact eval --env NAME`` and
``pointact.eval.evaluate``, with the :class:`EvalProtocol` it is evaluated under. The built-in
simulators register themselves the same way (``pointact.envs.metaworld``, ``.libero``, ``.rlbench``,
``.so101``, imported on the first registry lookup); a plugin does it in its own module (``docs/extending.md``).
"""

from __future__ import annotations

import importlib
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pointact.registry import Registry

__all__ = [
    "BUILTIN_ENV_MODULES",
    "ENVS",
    "Env",
    "EnvFactory",
    "EnvSpec",
    "EvalProtocol",
    "check_action",
    "default_headless_gl",
    "get_env_spec",
    "make_fast_renderer",
    "mujoco_extrinsics",
    "mujoco_far_m",
    "mujoco_intrinsics",
    "register_env",
    "registered_envs",
    "render_mujoco_camera",
    "render_mujoco_rgbd",
]

#: Depth beyond this fraction of MuJoCo's far plane is "nothing hit" (set to 0 = invalid).
FAR_PLANE_FRACTION = 0.95
#: In a colour pass MuJoCo draws the skybox into the depth buffer at about half the far plane
#: (0.54-0.71 of it for the Meta-World cameras); a depth-only pass does not draw it. The one-pass
#: RGB-D render treats depth beyond this fraction as the sky (0 = invalid): far enough that no
#: tabletop surface is cut (22 m in Meta-World), near enough for cameras of up to ~120° field of view.
SKY_DEPTH_FRACTION = 0.2


@runtime_checkable
class Env(Protocol):
    """One task of one benchmark (see the module docstring for the contract)."""

    action_dim: int
    instruction: str

    def reset(self, seed: int | None = None, *, render: bool = True) -> tuple[dict[str, Any], dict[str, Any]]: ...

    def step(self, action: np.ndarray, *, render: bool = True
             ) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]: ...

    def observe(self, render: bool = True) -> dict[str, Any]: ...

    def render_rgb(self, cam: str | None = None) -> np.ndarray: ...

    def close(self) -> None: ...


# ------------------------------------------------------------------------------ protocol
@dataclass(frozen=True)
class EvalProtocol:
    """How a benchmark is evaluated (written to ``results.json`` as ``protocol``).

    Attributes:
        episodes_per_task: episodes per task.
        max_steps: control steps per episode at most (``None``: the environment's own limit).
        parallel_envs: environments run in lockstep (one batched inference per replanning step).
        first_seed: episode ``k`` of task ``t`` (in the order given) has seed
            ``first_seed + t * SEED_STRIDE + k``.
        n_action_steps: actions executed from each chunk before replanning (``None``: the policy's).
        videos_per_task: the first episodes of each task saved as videos.
    """

    episodes_per_task: int = 20
    max_steps: int | None = 250
    parallel_envs: int = 20
    first_seed: int = 0
    n_action_steps: int | None = None
    videos_per_task: int = 1

    #: seeds of consecutive tasks start this far apart
    SEED_STRIDE = 10_000

    def __post_init__(self) -> None:
        for name in ("episodes_per_task", "parallel_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None (the env's limit), got {self.max_steps}")
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"n_action_steps must be >= 1 or None (the policy's), got {self.n_action_steps}")
        if self.first_seed < 0 or self.videos_per_task < 0:
            raise ValueError(f"first_seed and videos_per_task must be >= 0, got {self.first_seed}, "
                             f"{self.videos_per_task}")
        if self.episodes_per_task > self.SEED_STRIDE:
            raise ValueError(f"episodes_per_task must be <= {self.SEED_STRIDE} (seeds of tasks would overlap)")

    def task_seeds(self, task_index: int) -> list[int]:
        base = self.first_seed + task_index * self.SEED_STRIDE
        return list(range(base, base + self.episodes_per_task))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ------------------------------------------------------------------------------ registry
#: ``factory(task) -> Env``: a new environment of ``task`` (one of the spec's task names).
EnvFactory = Callable[[str], Env]


@dataclass(frozen=True)
class EnvSpec:
    """A registered environment.

    Attributes:
        name: what ``--env`` says.
        factory: ``factory(task) -> Env``.
        tasks: the tasks evaluated when none are given.
        protocol: the :class:`EvalProtocol` it is evaluated under unless the caller gives one.
        runner: ``"package.module:function"`` (or the function) that evaluates it, for a benchmark
            whose episodes need more than ``factory`` and the shared rollout loop (its own settings
            read from the checkpoint, a resumable episode log, one simulator launch for all tasks);
            ``None``: the shared runner, :func:`pointact.eval.runner.run_registered`. Called as
            ``runner(policy, spec, tasks, protocol, **options)``; a string is imported only then.
    """

    name: str
    factory: EnvFactory
    tasks: tuple[str, ...] = ()
    protocol: EvalProtocol = EvalProtocol()
    runner: str | Callable[..., dict[str, Any]] | None = None


#: The environments ``pointact eval --env`` knows, by name (the generic registry: nearest-name errors).
ENVS: Registry[EnvSpec] = Registry(
    "environment", hint="call pointact.envs.base.register_env in a module and pass --env module:name")

#: The built-in simulators' packages; each registers its environment when imported (no simulator import).
BUILTIN_ENV_MODULES = ("pointact.envs.metaworld", "pointact.envs.libero", "pointact.envs.rlbench",
                       "pointact.envs.so101")


def register_env(name: str, factory: EnvFactory, *, tasks: Sequence[str] = (), protocol: EvalProtocol | None = None,
                 runner: str | Callable[..., dict[str, Any]] | None = None, replace: bool = False) -> EnvSpec:
    """Register ``factory(task) -> Env`` under ``name`` for ``pointact eval --env name``.

    ``tasks``: the default task names (``--tasks`` overrides them); ``protocol``: the benchmark's
    :class:`EvalProtocol` (default ``EvalProtocol()``; the command line's options override its
    fields); ``runner``: see :class:`EnvSpec`. Registering a taken name raises unless ``replace``
    (or it is the same factory again, as when a module is re-imported).
    """
    if not name or ":" in name:
        raise ValueError(f"environment name must be non-empty and contain no ':', got {name!r}")
    if not callable(factory):
        raise ValueError(f"register_env({name!r}, ...): factory must be callable(task) -> Env, got {factory!r}")
    if protocol is not None and not isinstance(protocol, EvalProtocol):
        raise ValueError(f"register_env({name!r}, ...): protocol must be an EvalProtocol, got {protocol!r}")
    same = name in ENVS and ENVS.target(name).factory is factory
    spec = EnvSpec(name, factory, tuple(tasks), protocol or EvalProtocol(), runner)
    return ENVS.register(name, spec, replace=replace or same)


def _register_builtin_envs() -> None:
    for module in BUILTIN_ENV_MODULES:
        importlib.import_module(module)


def registered_envs() -> list[str]:
    _register_builtin_envs()
    return ENVS.names()


def get_env_spec(name: str) -> EnvSpec:
    """The spec of ``name``; ``"package.module:name"`` imports the module (which registers) first."""
    _register_builtin_envs()
    module, sep, short = name.rpartition(":")
    if sep:
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ValueError(f"--env {name!r}: cannot import {module!r} ({err}); is it on PYTHONPATH?") from err
        name = short
    return ENVS.get(name)


def check_action(action: Any, dim: int, layout: str, dtype: Any = np.float32) -> np.ndarray:
    """``action`` as a flat ``(dim,)`` array of ``dtype``; a wrong size or a non-finite value is refused.

    ``layout`` names the components for the message, e.g. ``"dx, dy, dz, gripper"``.
    """
    action = np.asarray(action, dtype=dtype).reshape(-1)
    if action.shape != (dim,):
        raise ValueError(f"actions are {dim}-D ({layout}), got shape {action.shape}")
    if not np.all(np.isfinite(action)):
        raise ValueError(f"action must be finite, got {action}")
    return action


# ------------------------------------------------------------------------------ MuJoCo cameras
def default_headless_gl() -> None:
    """Default MuJoCo (and PyOpenGL) to headless EGL unless the user chose a backend.

    MuJoCo picks its OpenGL backend when it is first imported, so call this before ``import mujoco``.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def mujoco_intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """OpenCV ``K_cam`` (3, 3) float32 of a MuJoCo camera rendered at ``height x width`` pixels.

    ``f = 0.5 H / tan(fovy / 2)`` (square pixels), principal point ``((W - 1) / 2, (H - 1) / 2)``:
    integer pixel coordinates are pixel centres, as in :func:`pointact.geometry.backproject_depth`.
    """
    from pointact.geometry.camera import make_intrinsics

    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"fovy must be in (0, 180) degrees, got {fovy_deg}")
    f = 0.5 * height / math.tan(0.5 * math.radians(float(fovy_deg)))
    return make_intrinsics(f, f, 0.5 * (width - 1), 0.5 * (height - 1))


def mujoco_extrinsics(data: Any, cam_id: int, rotated_180: bool = False) -> np.ndarray:
    """``T_world_cam`` (4, 4) float32 of MuJoCo camera ``cam_id`` as an OpenCV camera.

    MuJoCo cameras look along -z with y up: ``R_world_cv = cam_xmat @ diag(1, -1, -1)``. For an
    image delivered rotated by 180° about the optical axis (``rotated_180``: Meta-World's
    upside-down ``corner*`` cameras) x and y flip as well: ``cam_xmat @ diag(-1, 1, -1)``.
    """
    flip = np.diag([-1.0, 1.0, -1.0]) if rotated_180 else np.diag([1.0, -1.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = data.cam_xmat[cam_id].reshape(3, 3) @ flip
    T[:3, 3] = data.cam_xpos[cam_id]
    return T.astype(np.float32)


def mujoco_far_m(model: Any) -> float:
    """MuJoCo's far clipping plane in metres (``vis.map.zfar`` is relative to the model extent)."""
    return float(model.vis.map.zfar * model.stat.extent)


def make_fast_renderer(mujoco: Any, model: Any, height: int, width: int) -> Any:
    """A ``mujoco.Renderer`` without multisampling, shadows or reflections (several times faster)."""
    model.vis.quality.offsamples = 0  # before the GL context exists: no multisample buffer
    renderer = mujoco.Renderer(model, height, width)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return renderer


def render_mujoco_camera(renderer: Any, data: Any, cam_id: int, far_m: float, depth: bool = False,
                         rotated_180: bool = False, decorate: Callable[[Any], None] | None = None) -> np.ndarray:
    """One frame of ``cam_id``: uint8 (H, W, 3) RGB or float32 (H, W) depth in metres, row 0 = top.

    ``mujoco.Renderer`` already linearises depth to metres along the optical axis; pixels beyond
    :data:`FAR_PLANE_FRACTION` of the far plane ``far_m`` (:func:`mujoco_far_m`: nothing hit) become
    0. ``rotated_180`` rotates the image by 180° (cameras whose up vector points down). Returns a
    fresh contiguous array (the renderer may reuse its buffer). ``decorate(scene)``, when given, adds
    visual-only geoms to the ``mujoco.MjvScene`` after it is built (a goal marker the model lacks).
    """
    if depth:
        renderer.enable_depth_rendering()
    renderer.update_scene(data, camera=cam_id)
    if decorate is not None:
        decorate(renderer.scene)
    img = renderer.render()
    if depth:
        renderer.disable_depth_rendering()
    if rotated_180:
        img = img[::-1, ::-1]
    if not depth:
        return np.array(img, copy=True, order="C")
    img = np.array(img, dtype=np.float32, copy=True, order="C")
    img[img > FAR_PLANE_FRACTION * far_m] = 0.0
    return img


def render_mujoco_segmentation(renderer: Any, data: Any, cam_id: int, rotated_180: bool = False) -> np.ndarray:
    """Per-pixel object ids of ``cam_id``: int32 ``(H, W, 2)``, ``[..., 0]`` the object id, ``[..., 1]``
    its ``mjtObj`` type (``mjOBJ_GEOM`` or ``mjOBJ_SITE``); ``(-1, -1)`` where nothing is hit; row 0 =
    top, ``rotated_180`` as in :func:`render_mujoco_camera`. The same scene and camera as the colour
    and depth passes, so pixel ``(v, u)`` labels the depth reading ``(v, u)``."""
    renderer.enable_segmentation_rendering()
    try:
        renderer.update_scene(data, camera=cam_id)
        seg = renderer.render()
    finally:
        renderer.disable_segmentation_rendering()
    if rotated_180:
        seg = seg[::-1, ::-1]
    return np.array(seg, dtype=np.int32, copy=True, order="C")


def _opengl_depth_to_metres(z: np.ndarray, model: Any) -> np.ndarray:
    """Depth-buffer values (reversed Z, as MuJoCo renders) -> float32 metres along the optical axis.

    The arithmetic of ``mujoco.Renderer.render`` in depth mode (float32 projection coefficients,
    float64 division), so both give the same bits.
    """
    extent = model.stat.extent
    zfar, znear = np.float32(model.vis.map.zfar * extent), np.float32(model.vis.map.znear * extent)
    c_coef = -(zfar + znear) / (zfar - znear)
    d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
    c_coef, d_coef = np.float32(-0.5) * c_coef - np.float32(0.5), np.float32(-0.5) * d_coef  # reversed Z
    return (d_coef / (z.astype(np.float64) + c_coef)).astype(np.float32)


def render_mujoco_rgbd(renderer: Any, data: Any, cam_id: int, far_m: float, rotated_180: bool = False,
                       decorate: Callable[[Any], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 (H, W, 3) and depth float32 (H, W) metres of ``cam_id`` from **one** render pass.

    The same images as two :func:`render_mujoco_camera` calls (colour, then depth) at about half
    the cost: one ``mjr_render`` whose colour and depth buffers are both read. The colour pass also
    draws the skybox into the depth buffer; those pixels (beyond :data:`SKY_DEPTH_FRACTION` of
    ``far_m``) become 0, as the depth-only pass leaves them (tested pixel for pixel on the
    Meta-World cameras). Not for every scene: in LIBERO's, the colour pass's depth differs from
    the depth-only pass in ~15 % of the pixels (by up to 2 m), so LIBERO keeps the two passes.
    Uses the renderer's GL context directly; a ``mujoco.Renderer`` without those members (another
    MuJoCo release) falls back to the two passes. ``decorate``: as in :func:`render_mujoco_camera`.
    """
    rect, scene, context = (getattr(renderer, name, None) for name in ("_rect", "_scene", "_mjr_context"))
    if rect is None or scene is None or context is None:
        return (render_mujoco_camera(renderer, data, cam_id, far_m, depth=False, rotated_180=rotated_180,
                                     decorate=decorate),
                render_mujoco_camera(renderer, data, cam_id, far_m, depth=True, rotated_180=rotated_180,
                                     decorate=decorate))
    from mujoco import _render

    renderer.update_scene(data, camera=cam_id)
    if decorate is not None:
        decorate(scene)
    gl_context = getattr(renderer, "_gl_context", None)
    if gl_context is not None:
        gl_context.make_current()
    h, w = renderer.height, renderer.width
    rgb, z = np.empty((h, w, 3), np.uint8), np.empty((h, w), np.float32)
    _render.mjr_render(rect, scene, context)
    _render.mjr_readPixels(rgb, z, rect, context)  # OpenGL rows: bottom first
    depth = _opengl_depth_to_metres(z, renderer.model)
    rows = slice(None) if rotated_180 else slice(None, None, -1)  # flip rows; a 180° turn flips them back
    cols = slice(None, None, -1) if rotated_180 else slice(None)
    rgb = np.ascontiguousarray(rgb[rows, cols])
    depth = np.ascontiguousarray(depth[rows, cols])
    depth[depth > SKY_DEPTH_FRACTION * far_m] = 0.0
    return rgb, depth
