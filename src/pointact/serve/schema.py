"""The observation a client sends, and its validation.

One request frame is one raw observation (one time step, unbatched), the dict of
``docs/architecture.md``::

    obs = {
        "images":      {cam: uint8 (H, W, 3)},     # RGB, row 0 = top; one per camera in spec.image_cameras
        "depths":      {cam: float (H, W)},        # metres along the camera z axis; 0 / inf / nan = invalid
        "K_cam":       {cam: float (3, 3)},        # OpenCV intrinsics
        "T_world_cam": {cam: float (4, 4)},        # camera -> world, OpenCV camera (x right, y down, z forward)
        "points":      float (N, C),               # instead of depths: xyz_world (m), rgb in [0, 1] (, normal)
        "state":       float (S,),                 # proprioception, robot units
        "instruction": str,                        # or "prompt" (the openpi name)
    }

The point cloud comes either from ``depths`` + ``K_cam`` + ``T_world_cam`` for every camera of
``spec.depth_cameras`` or from a ready ``points`` array (``points`` wins when both are present).
Float arrays may be float16/32/64 and are returned as float32; images must be uint8. Unknown
top-level keys are ignored. Every problem raises :class:`ObservationError` naming the key, what
was expected and what arrived.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

_POINT_COLUMNS = {3: "xyz_world", 6: "xyz_world, rgb in [0, 1]", 9: "xyz_world, rgb in [0, 1], normal"}
PointSource = Literal["depth", "points", "either", "none"]


class ObservationError(ValueError):
    """The observation does not match the server's schema; the message says which key and why."""


@dataclass(frozen=True)
class ServeLimits:
    """Bounds that keep a hostile or buggy client from exhausting the server or the model.

    ``max_frame_bytes`` is enforced by the websocket layer (the connection is closed with code
    1009 "message too big" before the frame is buffered); the others by :func:`validate_observation`:

    - ``max_points``: rows of a ready ``points`` array;
    - ``max_image_side`` / ``max_pixels``: the longest image / depth side, and the pixels of all
      cameras of one request together (H x W summed; the back-projection and the image resize run
      on the single model worker, so this bounds the work of one request);
    - ``max_cameras``, ``max_instruction_chars``;
    - ``max_abs_coord_m``: bound on ``|xyz|`` (metres) of ready points and of camera positions;
    - ``max_abs_value``: bound on ``|x|`` of every other float input (state, intrinsics, extra
      point columns), so finite but extreme values cannot overflow the model into NaN.
    """

    max_frame_bytes: int = 64 * 1024 * 1024
    max_points: int = 1_000_000
    max_image_side: int = 4096
    max_pixels: int = 4 * 1024 * 1024
    max_cameras: int = 8
    max_instruction_chars: int = 4096
    max_abs_coord_m: float = 1000.0
    max_abs_value: float = 1e6

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if name in _FLOAT_LIMITS:
                if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < float("inf"):
                    raise ValueError(f"ServeLimits.{name} must be a positive finite number, got {value!r}")
            elif not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ServeLimits.{name} must be a positive int, got {value!r}")
        if self.max_frame_bytes < 1024:
            raise ValueError(f"ServeLimits.max_frame_bytes must be >= 1024, got {self.max_frame_bytes}")


_FLOAT_LIMITS = ("max_abs_coord_m", "max_abs_value")


@dataclass(frozen=True)
class ObservationSpec:
    """What a policy needs in each observation.

    ``image_cameras``: views whose RGB the policy reads (VLM input and point colours);
    ``depth_cameras``: views back-projected into the point cloud (default: ``image_cameras``);
    ``state_dim``: length S of ``state``; ``point_source``: ``"depth"``, ``"points"``, ``"either"`` or
    ``"none"`` (the policy reads no point cloud: depth / points keys are ignored);
    ``point_channels``: columns a ready ``points`` array needs at least (3 xyz, 6 + rgb, 9 + normals); ``require_instruction``: whether a
    non-empty ``instruction`` / ``prompt`` is required.
    """

    image_cameras: tuple[str, ...]
    state_dim: int
    depth_cameras: tuple[str, ...] | None = None
    point_source: PointSource = "either"
    point_channels: int = 6
    require_instruction: bool = True
    notes: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.image_cameras, tuple) or not all(isinstance(c, str) and c for c in self.image_cameras):
            raise ValueError(f"image_cameras must be a tuple of camera names, got {self.image_cameras!r}")
        if self.depth_cameras is None:
            object.__setattr__(self, "depth_cameras", self.image_cameras)
        elif not isinstance(self.depth_cameras, tuple) or not all(isinstance(c, str) and c for c in self.depth_cameras):
            raise ValueError(f"depth_cameras must be a tuple of camera names or None, got {self.depth_cameras!r}")
        if not isinstance(self.state_dim, int) or self.state_dim < 0:
            raise ValueError(f"state_dim must be an int >= 0, got {self.state_dim!r}")
        if self.point_source not in ("depth", "points", "either", "none"):
            raise ValueError(f"point_source must be 'depth', 'points', 'either' or 'none', got {self.point_source!r}")
        if self.point_source in ("depth", "either") and not self.depth_cameras:
            raise ValueError("point_source allows depth but depth_cameras is empty; name the depth cameras")
        if not isinstance(self.point_channels, int) or self.point_channels < 3:
            raise ValueError(f"point_channels must be an int >= 3 (xyz first), got {self.point_channels!r}")

    def describe(self) -> dict[str, Any]:
        """The schema as plain msgpack-able data, sent in the server's metadata frame."""
        depth_cams = list(self.depth_cameras or ())
        schema: dict[str, Any] = {
            "images": {"cameras": list(self.image_cameras), "dtype": "uint8", "shape": "(H, W, 3)"},
            "state": {"dtype": "float32", "shape": f"({self.state_dim},)", "units": "robot"},
            "instruction": {"type": "str", "alias": "prompt", "required": self.require_instruction},
            "point_source": self.point_source,
        }
        if self.point_source in ("depth", "either"):
            schema.update(
                depths={"cameras": depth_cams, "dtype": "float32", "shape": "(H, W)", "units": "m"},
                K_cam={"cameras": depth_cams, "dtype": "float32", "shape": "(3, 3)"},
                T_world_cam={"cameras": depth_cams, "dtype": "float32", "shape": "(4, 4)", "frame": "camera->world, OpenCV"},
            )
        if self.point_source in ("points", "either"):
            schema["points"] = {"dtype": "float32", "shape": f"(N, {self.point_channels})",
                                "columns": _POINT_COLUMNS.get(self.point_channels, "xyz_world, ...")}
        if self.notes:
            schema["notes"] = dict(self.notes)
        return schema


def spec_from_processor(processor: Any) -> ObservationSpec:
    """The schema of a checkpoint, derived from its processor (``pointact.policy.processor.ProcessorConfig``).

    ``image_cameras``: the VLM views in training order, then the cloud's coloured views;
    ``depth_cameras``: exactly the cameras the training cloud was back-projected from; the
    recorded image sizes go into ``notes``.
    """
    notes = {}
    if processor.use_points:
        notes["point_cloud"] = repr(processor.point_cloud)
    if processor.camera_hw:
        notes["camera_hw"] = ", ".join(f"{c}: {h}x{w}" for c, (h, w) in processor.camera_hw.items())
    return ObservationSpec(
        image_cameras=processor.rgb_cameras,
        state_dim=processor.state_dim,
        depth_cameras=processor.depth_cameras if processor.use_points else None,
        point_source="either" if processor.use_points else "none",
        point_channels=processor.point_columns,
        notes=notes,
    )


def _float_array(value: Any, where: str, shape: tuple[int | None, ...], finite: bool) -> np.ndarray:
    """Check ``value`` is a float ndarray of ``shape`` (``None`` = any size); return float32 copy."""
    if not isinstance(value, np.ndarray):
        raise ObservationError(f"{where} must be a numpy array of shape {_fmt(shape)}, got {type(value).__name__}")
    if value.dtype.kind != "f":
        raise ObservationError(
            f"{where} must be a float array (float32), got dtype {value.dtype}; send np.asarray(x, dtype=np.float32)"
        )
    _check_shape(value, where, shape)
    out = np.array(value, dtype=np.float32, order="C")
    if finite and not np.isfinite(out).all():
        raise ObservationError(f"{where} contains NaN or inf")
    return out


def _check_bound(arr: np.ndarray, where: str, bound: float, units: str = "") -> None:
    """Raise when a finite ``arr`` holds a value with ``|x| > bound``."""
    if arr.size and float(np.abs(arr).max()) > bound:
        raise ObservationError(
            f"{where} holds values up to {float(np.abs(arr).max()):.3g}{units}; the server accepts |x| <= {bound:g}{units} "
            "(check the units and the frame)"
        )


def _fmt(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("N" if d is None else str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def _check_shape(value: np.ndarray, where: str, shape: tuple[int | None, ...]) -> None:
    ok = value.ndim == len(shape) and all(e is None or e == d for d, e in zip(value.shape, shape))
    if not ok:
        raise ObservationError(f"{where} must have shape {_fmt(shape)}, got {value.shape}")


def _camera_dict(obs: dict, key: str, cameras: tuple[str, ...], limits: ServeLimits) -> dict:
    if key not in obs:
        raise ObservationError(f"observation is missing key {key!r} (needed for cameras {list(cameras)})")
    value = obs[key]
    if not isinstance(value, dict):
        raise ObservationError(f"obs[{key!r}] must be a dict camera name -> array, got {type(value).__name__}")
    if len(value) > limits.max_cameras:
        raise ObservationError(f"obs[{key!r}] has {len(value)} cameras, the limit is {limits.max_cameras}")
    missing = [c for c in cameras if c not in value]
    if missing:
        raise ObservationError(
            f"obs[{key!r}] is missing cameras {missing} (has {sorted(map(str, value))}); "
            f"this policy needs {list(cameras)}"
        )
    return value


def _instruction(value: Any, key: str) -> str:
    """``obs[key]`` (str, numpy str or UTF-8 bytes) as ``str``."""
    if isinstance(value, bytes):
        try:
            return value.decode("utf-8")
        except UnicodeDecodeError as err:
            raise ObservationError(
                f"obs[{key!r}] is bytes that are not valid UTF-8 ({err.reason} at byte {err.start}); send a str"
            ) from None
    if isinstance(value, str):
        return str(value)
    raise ObservationError(f"obs[{key!r}] must be a string, got {type(value).__name__}")


def _check_intrinsics(K: np.ndarray, where: str, limits: ServeLimits) -> None:
    _check_bound(K, where, limits.max_abs_value)
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], (0.0, 0.0, 1.0), atol=1e-6):
        raise ObservationError(
            f"{where} must be OpenCV intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 pixels, "
            f"got {K.tolist()}"
        )


def _check_pose(T: np.ndarray, where: str, limits: ServeLimits) -> None:
    R = T[:3, :3].astype(np.float64)
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0), atol=1e-5) or not np.allclose(R.T @ R, np.eye(3), atol=1e-2):
        raise ObservationError(
            f"{where} must be a rigid 4x4 transform (orthonormal rotation, last row 0 0 0 1), got {T.tolist()}"
        )
    _check_bound(T[:3, 3], f"{where} (camera position)", limits.max_abs_coord_m, " m")


def _check_points(pts: np.ndarray, limits: ServeLimits) -> None:
    """Magnitudes of a finite ready cloud: xyz metres, rgb in [0, 1], other columns bounded."""
    _check_bound(pts[:, :3], "obs['points'][:, :3] (xyz_world)", limits.max_abs_coord_m, " m")
    if pts.shape[1] >= 6:
        rgb = pts[:, 3:6]
        if rgb.size and (float(rgb.min()) < -1e-3 or float(rgb.max()) > 1.0 + 1e-3):
            raise ObservationError(
                f"obs['points'][:, 3:6] (rgb) must be in [0, 1], got values in [{float(rgb.min()):.3g}, "
                f"{float(rgb.max()):.3g}]; divide 0..255 colours by 255"
            )
    if pts.shape[1] > 6:
        _check_bound(pts[:, 6:], "obs['points'][:, 6:]", limits.max_abs_value)


def validate_observation(obs: Any, spec: ObservationSpec, limits: ServeLimits | None = None) -> dict:
    """Check one decoded request against ``spec`` and ``limits``; return a clean raw observation.

    The result holds writable C-contiguous copies (``images`` uint8, everything else float32),
    only the cameras of the spec, ``instruction`` as ``str`` and no ``prompt`` alias; a ready
    ``points`` array replaces the depth keys. Every float is finite and within ``limits`` (depth
    excepted: 0 / inf / NaN mark invalid pixels, but at least one pixel must be valid). Raises
    :class:`ObservationError`.
    """
    limits = limits or ServeLimits()
    if not isinstance(obs, dict):
        raise ObservationError(f"the request must be a dict (msgpack map), got {type(obs).__name__}")
    pixels = _PixelBudget(limits.max_pixels)
    out: dict[str, Any] = {"images": _validate_images(obs, spec, limits, pixels)}
    if spec.point_source == "points" and "points" not in obs:
        raise ObservationError(f"observation is missing key 'points' (float32 (N, {spec.point_channels}))")
    if spec.point_source == "none":
        pass
    elif "points" in obs and spec.point_source != "depth":
        out["points"] = _validate_points(obs["points"], spec, limits)
    else:
        out.update(_validate_depths(obs, spec, limits, out["images"], pixels))
    out["state"] = _validate_state(obs, spec, limits)
    out["instruction"] = _validate_instruction(obs, spec, limits)
    return out


class _PixelBudget:
    """The pixels of one request over all its cameras (images, and depths without an image), capped."""

    def __init__(self, max_pixels: int) -> None:
        self.max_pixels, self.pixels = max_pixels, 0

    def count(self, where: str, hw: tuple[int, ...]) -> None:
        self.pixels += int(hw[0]) * int(hw[1])
        if self.pixels > self.max_pixels:
            raise ObservationError(
                f"{where} brings the request to {self.pixels} pixels; the server accepts at most {self.max_pixels} "
                "pixels over all cameras of one request (resize the images, or start the server with a larger "
                "--max-pixels)"
            )


def _validate_images(obs: dict, spec: ObservationSpec, limits: ServeLimits,
                     pixels: _PixelBudget) -> dict[str, np.ndarray]:
    """``obs['images']``: the spec's cameras as C-contiguous uint8 ``(H, W, 3)`` copies."""
    images_in = _camera_dict(obs, "images", spec.image_cameras, limits) if spec.image_cameras else {}
    images: dict[str, np.ndarray] = {}
    for cam in spec.image_cameras:
        img, where = images_in[cam], f"obs['images'][{cam!r}]"
        if not isinstance(img, np.ndarray):
            raise ObservationError(f"{where} must be a numpy array (H, W, 3) uint8, got {type(img).__name__}")
        if img.dtype != np.uint8:
            raise ObservationError(f"{where} must be uint8 RGB (H, W, 3), got dtype {img.dtype}; scale to 0..255")
        _check_shape(img, where, (None, None, 3))
        if max(img.shape[:2]) > limits.max_image_side or min(img.shape[:2]) < 1:
            raise ObservationError(f"{where} has size {img.shape[:2]}; each side must be 1..{limits.max_image_side}")
        pixels.count(where, img.shape[:2])
        images[cam] = np.array(img, order="C")
    return images


def _validate_points(pts: Any, spec: ObservationSpec, limits: ServeLimits) -> np.ndarray:
    """``obs['points']``: float32 ``(N, C)``, ``1 <= N <= max_points``, finite and within the limits."""
    if isinstance(pts, np.ndarray) and pts.ndim >= 1 and pts.shape[0] > limits.max_points:
        raise ObservationError(f"obs['points'] has {pts.shape[0]} points, the limit is {limits.max_points}")
    points = _float_array(pts, "obs['points']", (None, None), finite=True)
    if not spec.point_channels <= points.shape[1] <= 16:
        raise ObservationError(
            f"obs['points'] must have shape (N, {spec.point_channels}) [{_POINT_COLUMNS.get(spec.point_channels, 'xyz, ...')}], "
            f"got {points.shape}"
        )
    if points.shape[0] == 0:
        raise ObservationError("obs['points'] is empty; send at least one point")
    _check_points(points, limits)
    return points


def _validate_depths(obs: dict, spec: ObservationSpec, limits: ServeLimits, images: dict[str, np.ndarray],
                     pixels: _PixelBudget) -> dict[str, dict[str, np.ndarray]]:
    """``{"depths", "K_cam", "T_world_cam"}`` of the spec's depth cameras: depth float32 ``(H, W)`` aligned
    with the camera's image (at least one valid pixel over all cameras), ``K`` ``(3, 3)``, pose ``(4, 4)``."""
    cams = tuple(spec.depth_cameras or ())
    depths_in = _camera_dict(obs, "depths", cams, limits)
    k_in = _camera_dict(obs, "K_cam", cams, limits)
    t_in = _camera_dict(obs, "T_world_cam", cams, limits)
    depths, ks, ts = {}, {}, {}
    any_valid = False
    for cam in cams:
        where = f"obs['depths'][{cam!r}]"
        raw = depths_in[cam]
        if isinstance(raw, np.ndarray) and raw.ndim == 2 and max(raw.shape) > limits.max_image_side:
            raise ObservationError(f"{where} has size {raw.shape}; each side must be <= {limits.max_image_side}")
        if isinstance(raw, np.ndarray) and raw.ndim == 2 and cam not in images:
            pixels.count(where, raw.shape)
        depth = _float_array(raw, where, (None, None), finite=False)
        if cam in images and images[cam].shape[:2] != depth.shape:
            raise ObservationError(
                f"{where} has shape {depth.shape} but obs['images'][{cam!r}] is {images[cam].shape[:2]}; "
                "depth and RGB of one camera must be aligned"
            )
        any_valid = any_valid or bool(((depth > 0) & np.isfinite(depth)).any())
        depths[cam] = depth
        ks[cam] = _float_array(k_in[cam], f"obs['K_cam'][{cam!r}]", (3, 3), finite=True)
        _check_intrinsics(ks[cam], f"obs['K_cam'][{cam!r}]", limits)
        t = _float_array(t_in[cam], f"obs['T_world_cam'][{cam!r}]", (4, 4), finite=True)
        _check_pose(t, f"obs['T_world_cam'][{cam!r}]", limits)
        ts[cam] = t
    if cams and not any_valid:
        raise ObservationError(
            f"obs['depths'] has no valid pixel in cameras {list(cams)} (all 0 / inf / NaN): no point cloud "
            "can be built; check the depth stream (metres along the camera z axis)"
        )
    return {"depths": depths, "K_cam": ks, "T_world_cam": ts}


def _validate_state(obs: dict, spec: ObservationSpec, limits: ServeLimits) -> np.ndarray:
    """``obs['state']``: float32 ``(state_dim,)``, finite, within ``max_abs_value``."""
    if "state" not in obs:
        raise ObservationError(f"observation is missing key 'state' (float32 ({spec.state_dim},), robot units)")
    state = _float_array(obs["state"], "obs['state']", (spec.state_dim,), finite=True)
    _check_bound(state, "obs['state']", limits.max_abs_value)
    return state


def _validate_instruction(obs: dict, spec: ObservationSpec, limits: ServeLimits) -> str:
    """``obs['instruction']`` (or its ``prompt`` alias; both only when equal) as ``str``, ``""`` when absent
    and not required."""
    given = {k: _instruction(obs[k], k) for k in ("instruction", "prompt") if obs.get(k) is not None}
    if len(set(given.values())) > 1:
        raise ObservationError("obs has both 'instruction' and 'prompt' and they differ; send one of them")
    instruction = next(iter(given.values()), None)
    if instruction is None:
        if spec.require_instruction:
            raise ObservationError("observation is missing key 'instruction' (or 'prompt'): the task in words")
        instruction = ""
    if len(instruction) > limits.max_instruction_chars:
        raise ObservationError(
            f"obs['instruction'] has {len(instruction)} characters, the limit is {limits.max_instruction_chars}"
        )
    if spec.require_instruction and not instruction.strip():
        raise ObservationError("obs['instruction'] is empty; say the task in words")
    return instruction
