"""Reader of raw RLBench demonstrations (the ``dataset_generator.py`` on-disk format), no RLBench needed.

On-disk layout, per task (both layouts are read)::

    <root>/<task>/variation<N>/variation_descriptions.pkl          (per-variation layout)
    <root>/<task>/variation<N>/episodes/episode<M>/low_dim_obs.pkl
    <root>/<task>/variation<N>/episodes/episode<M>/<cam>_rgb/<i>.png
    <root>/<task>/variation<N>/episodes/episode<M>/<cam>_depth/<i>.png
    <root>/<task>/all_variations/episodes/episode<M>/...            (all-variations layout: the
        episode folder also holds variation_number.pkl and variation_descriptions.pkl)

``low_dim_obs.pkl`` is a pickled ``rlbench.demo.Demo`` of ``rlbench.backend.observation.Observation``
objects (images set to ``None``; they are the PNG files). It is unpickled with a restricted
unpickler that maps those two classes to the light local :class:`Demo` / :class:`Observation`
and otherwise only admits numpy arrays: no RLBench install is needed and no arbitrary code runs.

Depth PNGs hold the depth normalised to ``[0, 1]`` between the camera's near and far planes as a
24-bit integer in the RGB channels: ``d = (R * 65536 + G * 256 + B) / (2**24 - 1)``, metres =
``near + d * (far - near)`` (planar depth along the optical axis).

Camera convention. ``misc["<cam>_camera_extrinsics"]`` is the CoppeliaSim vision-sensor pose in
the world (camera -> world, ``p_world = E @ p_sensor``); the sensor looks along its +z axis with
+x to the image's left and +y to the image's top. ``misc["<cam>_camera_intrinsics"]`` therefore
has *negative* focal lengths (``f = -W / (2 tan(fov / 2))``) and the principal point at
``(W / 2, H / 2)``: RLBench projects with ``K @ [R^T | -R^T C]``. The same projection in the
OpenCV convention (x right, y down, z forward, positive focal lengths) is::

    T_world_cam = E @ diag(-1, -1, 1, 1)        K_cam = K @ diag(-1, -1, 1)

(:func:`rlbench_camera_to_opencv`); pixel ``(u, v)`` = (column, row) of the PNG, row 0 = top.
"""

from __future__ import annotations

import collections
import copyreg
import importlib
import io
import logging
import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

#: Scale of the 24-bit depth encoding (RLBench's ``DEPTH_SCALE``).
DEPTH_SCALE = 2**24 - 1
#: The cameras of RLBench's default observation config.
CAMERAS = ("front", "left_shoulder", "right_shoulder", "overhead", "wrist")
LOW_DIM_PICKLE = "low_dim_obs.pkl"
VARIATION_DESCRIPTIONS = "variation_descriptions.pkl"
VARIATION_NUMBER = "variation_number.pkl"


class Observation:
    """Light stand-in for ``rlbench.backend.observation.Observation`` (attributes from the pickle).

    The fields used here: ``gripper_pose`` (7,) ``[x, y, z, qx, qy, qz, qw]`` (world, metres),
    ``gripper_open`` (float 0 / 1), ``joint_velocities`` (7,), ``joint_positions`` (7,),
    ``ignore_collisions`` (float 0 / 1), ``misc`` (dict with the camera parameters), and the
    ``<cam>_rgb`` / ``<cam>_depth`` arrays when they are set (live observations, not the pickle).
    """

    def __init__(self, **fields: Any) -> None:
        self.__dict__.update(fields)

    def __getattr__(self, name: str) -> Any:
        # Fields missing from an old pickle read as None, like RLBench's disabled observations.
        if name.startswith("__"):
            raise AttributeError(name)
        return None


class Demo:
    """Light stand-in for ``rlbench.demo.Demo``: a sequence of :class:`Observation`."""

    def __init__(self, observations: list | None = None, random_seed: Any = None, **fields: Any) -> None:
        self._observations = list(observations or [])
        self.random_seed = random_seed
        self.__dict__.update(fields)

    def __len__(self) -> int:
        return len(self._observations)

    def __getitem__(self, i):
        return self._observations[i]

    def __iter__(self):
        return iter(self._observations)


_CLASS_MAP: dict[tuple[str, str], Any] = {
    ("rlbench.demo", "Demo"): Demo,
    ("rlbench.backend.observation", "Observation"): Observation,
    ("copyreg", "_reconstructor"): copyreg._reconstructor,
    ("copy_reg", "_reconstructor"): copyreg._reconstructor,
    ("builtins", "object"): object,
    ("__builtin__", "object"): object,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
}
#: The numpy globals that array / scalar pickles name, as exact (module, name) pairs: numpy 2
#: writes ``numpy._core.*``, numpy 1 ``numpy.core.*``. Each resolves to the object of the numpy
#: installed here; no module is imported by the name the pickle gives.
_NUMPY_GLOBALS: dict[tuple[str, str], tuple[str, str]] = {
    ("numpy", "ndarray"): ("numpy", "ndarray"),
    ("numpy", "dtype"): ("numpy", "dtype"),
    **{(f"numpy.{core}.multiarray", name): ("multiarray", name) for core in ("core", "_core")
       for name in ("_reconstruct", "scalar")},
    **{(f"numpy.{core}.numeric", "_frombuffer"): ("numeric", "_frombuffer") for core in ("core", "_core")},
}


def _numpy_global(where: str, name: str) -> Any:
    """``np.<name>`` (``where == "numpy"``) or ``numpy._core.<where>.<name>`` (``numpy.core`` on numpy 1)."""
    if where == "numpy":
        return getattr(np, name)
    try:
        module = importlib.import_module(f"numpy._core.{where}")
    except ImportError:  # numpy 1.x
        module = importlib.import_module(f"numpy.core.{where}")
    return getattr(module, name)


class RLBenchUnpickler(pickle.Unpickler):
    """Admits only RLBench's ``Demo`` / ``Observation`` (as local stand-ins), numpy arrays and
    scalars, and the standard containers, each by its exact (module, name); anything else raises
    ``pickle.UnpicklingError`` without importing anything."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _CLASS_MAP:
            return _CLASS_MAP[(module, name)]
        if (module, name) in _NUMPY_GLOBALS:
            return _numpy_global(*_NUMPY_GLOBALS[(module, name)])
        raise pickle.UnpicklingError(
            f"refusing to unpickle {module}.{name}: an RLBench low_dim_obs.pkl holds only Demo, "
            "Observation and numpy arrays"
        )


def load_pickle(path: str | Path) -> Any:
    """Unpickle an RLBench file (``low_dim_obs.pkl``, ``variation_descriptions.pkl``, ...) safely.

    Raises ``ValueError`` naming the file for every way the load can fail (a refused class, a
    truncated or corrupt file, arguments an allowed class rejects)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"RLBench file missing: {path}")
    with path.open("rb") as f:
        data = f.read()
    try:
        return RLBenchUnpickler(io.BytesIO(data), encoding="latin1").load()
    except pickle.UnpicklingError as err:
        if str(err).startswith("refusing to unpickle"):
            raise ValueError(f"{path}: {err}") from err
        raise ValueError(f"{path} cannot be read (UnpicklingError: {err}); {_REGENERATE}") from err
    except Exception as err:  # EOFError, TypeError, ValueError, ... from corrupt or crafted data
        raise ValueError(f"{path} cannot be read ({type(err).__name__}: {err}); {_REGENERATE}") from err


_REGENERATE = "the file is truncated or not an RLBench pickle: copy the dataset again or regenerate this episode"


def load_demo(path: str | Path) -> Demo:
    """``low_dim_obs.pkl`` (or its episode folder) -> :class:`Demo` of :class:`Observation`."""
    path = Path(path)
    if path.is_dir():
        path = path / LOW_DIM_PICKLE
    demo = load_pickle(path)
    if not isinstance(demo, Demo):
        raise ValueError(f"{path} holds a {type(demo).__name__}, expected an rlbench.demo.Demo")
    return demo


# ----------------------------------------------------------------------------- images and depth
def encode_depth_rgb(depth_m: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Depth in metres (H, W) -> the 24-bit RGB encoding uint8 (H, W, 3) of RLBench's depth PNGs."""
    if not far_m > near_m:
        raise ValueError(f"far ({far_m}) must be > near ({near_m}) metres")
    d = np.clip((np.asarray(depth_m, np.float64) - near_m) / (far_m - near_m), 0.0, 1.0)
    q = np.floor(d * DEPTH_SCALE + 0.5).astype(np.uint32)
    return np.stack([(q >> 16) & 255, (q >> 8) & 255, q & 255], axis=-1).astype(np.uint8)


def decode_depth_rgb(rgb: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """24-bit RGB-encoded depth uint8 (H, W, 3) -> float32 (H, W) metres along the optical axis."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] < 3 or rgb.dtype != np.uint8:
        raise ValueError(f"an RLBench depth PNG must decode to uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    q = rgb[..., 0].astype(np.float64) * 65536 + rgb[..., 1].astype(np.float64) * 256 + rgb[..., 2]
    return (near_m + q / DEPTH_SCALE * (far_m - near_m)).astype(np.float32)


def read_png(path: Path) -> np.ndarray:
    from PIL import Image

    if not path.is_file():
        raise FileNotFoundError(f"RLBench image missing: {path}")
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def rlbench_camera_to_opencv(extrinsics: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RLBench ``(extrinsics (4, 4) sensor -> world, intrinsics (3, 3))`` -> OpenCV ``(K_cam, T_world_cam)``.

    See the module docstring: ``T_world_cam = E @ diag(-1, -1, 1, 1)``, ``K_cam = K @ diag(-1, -1, 1)``.
    Positive-focal intrinsics (already OpenCV) are refused, to avoid converting twice.
    """
    E = np.asarray(extrinsics, np.float64)
    K = np.asarray(intrinsics, np.float64)
    if E.shape != (4, 4) or K.shape != (3, 3):
        raise ValueError(f"need extrinsics (4, 4) and intrinsics (3, 3), got {E.shape} and {K.shape}")
    if not (K[0, 0] < 0 and K[1, 1] < 0):
        raise ValueError(
            f"RLBench intrinsics have negative focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}; "
            "these look like OpenCV intrinsics already"
        )
    flip = np.diag([-1.0, -1.0, 1.0])
    T = E.copy()
    T[:3, :3] = E[:3, :3] @ flip
    return (K @ flip).astype(np.float32), T.astype(np.float32)


def camera_params(obs: Observation, cam: str) -> tuple[np.ndarray, np.ndarray, float, float]:
    """``(K_cam, T_world_cam, near_m, far_m)`` of ``cam`` from ``obs.misc`` (OpenCV convention)."""
    misc = obs.misc or {}
    keys = [f"{cam}_camera_extrinsics", f"{cam}_camera_intrinsics", f"{cam}_camera_near", f"{cam}_camera_far"]
    missing = [k for k in keys if k not in misc]
    if missing:
        raise ValueError(f"observation misc lacks {missing}; was camera {cam!r} enabled when the demo was recorded?")
    K, T = rlbench_camera_to_opencv(misc[keys[0]], misc[keys[1]])
    return K, T, float(misc[keys[2]]), float(misc[keys[3]])


def observation_state(obs: Observation) -> np.ndarray:
    """Proprioception float32 (8,): gripper pose ``[x, y, z, qx, qy, qz, qw]`` + ``gripper_open``."""
    pose = np.asarray(obs.gripper_pose, np.float32).reshape(-1)
    if pose.shape != (7,):
        raise ValueError(f"gripper_pose must be (7,) [x, y, z, qx, qy, qz, qw], got {pose.shape}")
    return np.concatenate([pose, [np.float32(obs.gripper_open)]]).astype(np.float32)


def pose_to_action(obs: Observation) -> np.ndarray:
    """Keyframe action float32 (7,) ``[x, y, z, euler_x, euler_y, euler_z, open]`` of ``obs``'s gripper
    (extrinsic 'xyz' Euler angles in radians, world frame: the point-classification head's layout)."""
    from pointact.geometry.rotations import quat_to_euler

    pose = np.asarray(obs.gripper_pose, np.float64).reshape(-1)
    euler = quat_to_euler(pose[3:7])
    return np.concatenate([pose[:3], euler, [float(obs.gripper_open)]]).astype(np.float32)


def action_to_pose(action: np.ndarray) -> np.ndarray:
    """``[x, y, z, euler_x, euler_y, euler_z, open]`` -> RLBench ``EndEffectorPoseViaPlanning`` +
    ``Discrete`` gripper action float64 (8,) ``[x, y, z, qx, qy, qz, qw, open]``."""
    from pointact.geometry.rotations import euler_to_quat

    a = np.asarray(action, np.float64).reshape(-1)
    if a.shape != (7,):
        raise ValueError(f"keyframe actions are (7,) [xyz, euler xyz, open], got {a.shape}")
    quat = euler_to_quat(a[3:6])
    return np.concatenate([a[:3], quat, [1.0 if a[6] > 0.5 else 0.0]])


def observation_to_raw(obs: Observation, cameras: tuple[str, ...], instruction: str,
                       images: dict[str, np.ndarray] | None = None,
                       depths: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """An RLBench observation -> the raw observation dict of ``docs/architecture.md``.

    Images / depths (metres) come from the arguments, else from ``obs.<cam>_rgb`` / ``obs.<cam>_depth``
    (live observations with ``depth_in_meters=True``).
    """
    out: dict[str, Any] = {"images": {}, "depths": {}, "K_cam": {}, "T_world_cam": {},
                           "state": observation_state(obs), "instruction": instruction}
    for cam in cameras:
        K, T, _, _ = camera_params(obs, cam)
        rgb = images[cam] if images is not None else getattr(obs, f"{cam}_rgb")
        depth = depths[cam] if depths is not None else getattr(obs, f"{cam}_depth")
        if rgb is None or depth is None:
            raise ValueError(f"observation has no {cam} rgb / depth; enable the camera's rgb and depth")
        out["images"][cam] = np.ascontiguousarray(rgb, dtype=np.uint8)
        out["depths"][cam] = np.asarray(depth, np.float32)
        out["K_cam"][cam], out["T_world_cam"][cam] = K, T
    return out


# ----------------------------------------------------------------------------- episodes on disk
@dataclass
class RLBenchEpisode:
    """One recorded demonstration: its folder, task, variation, descriptions and observations."""

    path: Path
    task: str
    variation: int
    descriptions: list[str]
    demo: Demo = field(repr=False)

    def __len__(self) -> int:
        return len(self.demo)

    @property
    def instruction(self) -> str:
        """The first variation description (RLBench's canonical instruction)."""
        return self.descriptions[0] if self.descriptions else self.task.replace("_", " ")

    def image(self, cam: str, i: int) -> np.ndarray:
        """RGB uint8 (H, W, 3) of frame ``i`` (row 0 = top)."""
        return read_png(self.path / f"{cam}_rgb" / f"{i}.png")

    def depth(self, cam: str, i: int) -> np.ndarray:
        """Depth float32 (H, W) metres of frame ``i``, decoded with the frame's near / far."""
        _, _, near, far = camera_params(self.demo[i], cam)
        return decode_depth_rgb(read_png(self.path / f"{cam}_depth" / f"{i}.png"), near, far)

    def frame(self, i: int, cameras: tuple[str, ...] = ("front",)) -> dict[str, Any]:
        """Frame ``i`` as the raw observation dict (images, depths in metres, OpenCV cameras, state)."""
        return observation_to_raw(
            self.demo[i], cameras, self.instruction,
            images={c: self.image(c, i) for c in cameras}, depths={c: self.depth(c, i) for c in cameras},
        )


_EPISODE_RE = re.compile(r"^episode(\d+)$")
_VARIATION_RE = re.compile(r"^variation(\d+)$")


def _num(p: Path, rx: re.Pattern) -> int:
    return int(rx.match(p.name).group(1))


def find_episodes(root: str | Path, task: str) -> list[Path]:
    """Episode folders of ``task`` under ``root`` (``<root>/<task>/...``, both layouts), sorted by
    (variation, episode). Raises ``FileNotFoundError`` naming the layouts when none is found."""
    task_dir = Path(root) / task
    found: list[Path] = []
    variations = sorted((p for p in task_dir.glob("variation*") if _VARIATION_RE.match(p.name)),
                        key=lambda p: _num(p, _VARIATION_RE))
    for vdir in [*variations, task_dir / "all_variations"]:
        eps = [p for p in (vdir / "episodes").glob("episode*") if _EPISODE_RE.match(p.name)]
        found.extend(sorted(eps, key=lambda p: _num(p, _EPISODE_RE)))
    if not found:
        raise FileNotFoundError(
            f"no RLBench episodes for task {task!r}: expected {task_dir}/variation<N>/episodes/episode<M>/ "
            f"or {task_dir}/all_variations/episodes/episode<M>/"
        )
    return found


def load_episode(path: str | Path, task: str | None = None) -> RLBenchEpisode:
    """Read one episode folder (either layout): demo, variation number and descriptions."""
    path = Path(path)
    demo = load_demo(path)
    vdir = path.parent.parent
    task = task or vdir.parent.name
    if (path / VARIATION_NUMBER).is_file():
        variation = int(load_pickle(path / VARIATION_NUMBER))
    elif _VARIATION_RE.match(vdir.name):
        variation = _num(vdir, _VARIATION_RE)
    else:
        raise ValueError(f"{path}: cannot tell the variation (no {VARIATION_NUMBER}, parent is not variation<N>)")
    desc_file = path / VARIATION_DESCRIPTIONS
    if not desc_file.is_file():
        desc_file = vdir / VARIATION_DESCRIPTIONS
    descriptions = [str(d) for d in load_pickle(desc_file)] if desc_file.is_file() else []
    return RLBenchEpisode(path, task, variation, descriptions, demo)
