"""Rotation representations and their conversions, batched, for numpy arrays AND torch tensors.

Every function takes arrays with any leading batch dims ``(...)`` and returns the same array type
(numpy in -> numpy out, torch in -> torch out, dtype and device kept; torch inputs stay
differentiable). Conventions, fixed for the whole project:

- **Matrices** ``(..., 3, 3)`` act on column vectors: ``p_a = R_a_b @ p_b``.
- **Quaternions** ``(..., 4)`` are ``xyzw`` (scalar last, as scipy and ROS); outputs are unit
  norm with ``w >= 0`` (the canonical one of ``q`` / ``-q``).
- **Euler** ``(..., 3)`` angles in radians ``(a, b, c)`` are *extrinsic* ``'xyz'`` exactly as
  scipy's lowercase ``Rotation.from_euler("xyz", ...)``: rotate about the fixed world x by ``a``,
  then fixed y by ``b``, then fixed z by ``c``, i.e. ``R = Rz(c) @ Ry(b) @ Rx(a)``.
  Output ranges: ``a, c in (-pi, pi]``, ``b in [-pi/2, pi/2]``; at gimbal lock (``|b| = pi/2``)
  ``a`` is set to 0.
- **rot6d** ``(..., 6)`` (Zhou et al. 2019) is the first two *columns* of ``R``, concatenated:
  ``[R[:, 0], R[:, 1]]``; decoding applies Gram-Schmidt, so any non-degenerate 6-vector maps
  to a rotation.
- **Axis-angle** ``(..., 3)`` is the rotation vector ``angle * unit_axis`` (angle in radians,
  right-hand rule), as scipy's ``as_rotvec``; the returned angle is in ``[0, pi]``.
- **Yaw** is a rotation about the world z axis (gravity is ``-z``).
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

Array = Any  # numpy.ndarray or torch.Tensor

__all__ = [
    "apply_rotation",
    "axis_angle_to_matrix",
    "euler_to_matrix",
    "euler_to_quat",
    "matrix_to_axis_angle",
    "matrix_to_euler",
    "matrix_to_quat",
    "matrix_to_rot6d",
    "quat_conjugate",
    "quat_multiply",
    "quat_to_euler",
    "quat_to_matrix",
    "rot6d_to_matrix",
    "rotation_angle",
    "wrap_angle",
    "yaw_matrix",
]


def _xp(x: Array) -> ModuleType:
    """The array namespace of ``x``: ``numpy`` or ``torch`` (imported only when a tensor is seen)."""
    if isinstance(x, np.ndarray | np.generic | float | int | list | tuple):
        return np
    if type(x).__module__.startswith("torch"):
        import torch

        return torch
    raise ValueError(f"rotations take numpy arrays or torch tensors, got {type(x).__name__}")


def _as_array(x: Array) -> Array:
    if isinstance(x, list | tuple | float | int):
        return np.asarray(x, dtype=np.float64)
    return x


def _check_last(x: Array, shape: tuple[int, ...], name: str) -> None:
    if tuple(x.shape[len(x.shape) - len(shape) :]) != shape or len(x.shape) < len(shape):
        dims = ", ".join(str(s) for s in shape)
        raise ValueError(f"{name} must have shape (..., {dims}), got {tuple(x.shape)}")


def _normalize(v: Array, xp: ModuleType, eps: float = 1e-12) -> Array:
    n = xp.linalg.norm(v, axis=-1, keepdims=True)
    return v / xp.clip(n, eps, None)


def wrap_angle(a_rad: Array) -> Array:
    """Angles wrapped to ``(-pi, pi]`` (same shape)."""
    a_rad = _as_array(a_rad)
    xp = _xp(a_rad)
    w = xp.remainder(a_rad + np.pi, 2 * np.pi) - np.pi
    return xp.where(w == -np.pi, w + 2 * np.pi, w)


def quat_to_matrix(q_xyzw: Array) -> Array:
    """Unit quaternion(s) ``(..., 4)`` xyzw -> rotation matrices ``(..., 3, 3)`` (normalised first)."""
    q = _as_array(q_xyzw)
    _check_last(q, (4,), "q_xyzw")
    xp = _xp(q)
    q = _normalize(q, xp)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        xp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        xp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ]
    return xp.stack(rows, axis=-2)


def matrix_to_quat(R: Array) -> Array:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` xyzw with ``w >= 0``.

    Numerically stable for all rotations: the four Shepperd candidates are computed and the one
    with the largest denominator is taken per matrix (vectorised, no branches).
    """
    R = _as_array(R)
    _check_last(R, (3, 3), "R")
    xp = _xp(R)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 * (x^2, y^2, z^2, w^2): pick the largest component to divide by.
    sq = xp.stack(
        [1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], axis=-1
    )
    # Candidate quaternions (unnormalised, each = 4 * q_k * q) for k = x, y, z, w.
    cand = xp.stack(
        [
            xp.stack([sq[..., 0], m01 + m10, m02 + m20, m21 - m12], axis=-1),
            xp.stack([m01 + m10, sq[..., 1], m12 + m21, m02 - m20], axis=-1),
            xp.stack([m02 + m20, m12 + m21, sq[..., 2], m10 - m01], axis=-1),
            xp.stack([m21 - m12, m02 - m20, m10 - m01, sq[..., 3]], axis=-1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4 components)
    best = xp.argmax(sq, axis=-1)  # (...,)
    if xp is np:
        q = np.take_along_axis(cand, best[..., None, None].repeat(4, axis=-1), axis=-2)[..., 0, :]
    else:
        idx = best[..., None, None].expand(*best.shape, 1, 4)
        q = xp.gather(cand, -2, idx)[..., 0, :]
    q = _normalize(q, xp)
    return xp.where(q[..., 3:4] < 0, -q, q)


def quat_multiply(q1_xyzw: Array, q2_xyzw: Array) -> Array:
    """Hamilton product ``q1 * q2`` ``(..., 4)`` xyzw (rotation ``q2`` first, then ``q1``)."""
    q1, q2 = _as_array(q1_xyzw), _as_array(q2_xyzw)
    _check_last(q1, (4,), "q1_xyzw")
    _check_last(q2, (4,), "q2_xyzw")
    xp = _xp(q1)
    x1, y1, z1, w1 = q1[..., 0], q1[..., 1], q1[..., 2], q1[..., 3]
    x2, y2, z2, w2 = q2[..., 0], q2[..., 1], q2[..., 2], q2[..., 3]
    return xp.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def quat_conjugate(q_xyzw: Array) -> Array:
    """Conjugate (= inverse for unit quaternions) ``(..., 4)`` xyzw."""
    q = _as_array(q_xyzw)
    _check_last(q, (4,), "q_xyzw")
    xp = _xp(q)
    return xp.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def _axis_rotations(a: Array, xp: ModuleType, axis: int) -> Array:
    c, s = xp.cos(a), xp.sin(a)
    o, z = xp.ones_like(a), xp.zeros_like(a)
    if axis == 0:
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == 1:
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def yaw_matrix(yaw_rad: Array) -> Array:
    """Rotation(s) about the world z axis by ``yaw_rad`` ``(...)`` -> ``(..., 3, 3)``."""
    a = _as_array(yaw_rad)
    return _axis_rotations(a, _xp(a), 2)


def euler_to_matrix(euler_xyz_rad: Array) -> Array:
    """Extrinsic ``'xyz'`` Euler angles ``(..., 3)`` rad -> ``(..., 3, 3)``: ``Rz(c) Ry(b) Rx(a)``."""
    e = _as_array(euler_xyz_rad)
    _check_last(e, (3,), "euler_xyz_rad")
    xp = _xp(e)
    rx = _axis_rotations(e[..., 0], xp, 0)
    ry = _axis_rotations(e[..., 1], xp, 1)
    rz = _axis_rotations(e[..., 2], xp, 2)
    return rz @ ry @ rx


def matrix_to_euler(R: Array, gimbal_eps: float = 1e-6) -> Array:
    """``(..., 3, 3)`` -> extrinsic ``'xyz'`` Euler angles ``(..., 3)`` rad (see module docstring)."""
    R = _as_array(R)
    _check_last(R, (3, 3), "R")
    xp = _xp(R)
    sb = xp.clip(-R[..., 2, 0], -1.0, 1.0)
    cb = xp.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    locked = cb < gimbal_eps
    a = xp.arctan2(R[..., 2, 1], R[..., 2, 2])
    c = xp.arctan2(R[..., 1, 0], R[..., 0, 0])
    # Gimbal lock: only a -/+ c is defined; set a = 0 and solve c from the top-left 2x2 block.
    c_locked = xp.arctan2(-R[..., 0, 1], R[..., 1, 1])
    a = xp.where(locked, xp.zeros_like(a), a)
    c = xp.where(locked, c_locked, c)
    b = xp.arctan2(sb, cb)  # more accurate than arcsin near +-pi/2
    return xp.stack([wrap_angle(a), b, wrap_angle(c)], axis=-1)


def euler_to_quat(euler_xyz_rad: Array) -> Array:
    """Extrinsic ``'xyz'`` Euler ``(..., 3)`` rad -> xyzw quaternions ``(..., 4)``."""
    return matrix_to_quat(euler_to_matrix(euler_xyz_rad))


def quat_to_euler(q_xyzw: Array) -> Array:
    """xyzw quaternions ``(..., 4)`` -> extrinsic ``'xyz'`` Euler ``(..., 3)`` rad."""
    return matrix_to_euler(quat_to_matrix(q_xyzw))


def matrix_to_rot6d(R: Array) -> Array:
    """``(..., 3, 3)`` -> ``(..., 6)`` = first two columns ``[R[:, 0], R[:, 1]]``."""
    R = _as_array(R)
    _check_last(R, (3, 3), "R")
    xp = _xp(R)
    cols = [R[..., :, 0], R[..., :, 1]]
    return xp.concatenate(cols, axis=-1)


def rot6d_to_matrix(r6: Array) -> Array:
    """``(..., 6)`` -> ``(..., 3, 3)`` by Gram-Schmidt on the two column vectors."""
    r6 = _as_array(r6)
    _check_last(r6, (6,), "rot6d")
    xp = _xp(r6)
    a1, a2 = r6[..., 0:3], r6[..., 3:6]
    b1 = _normalize(a1, xp)
    b2 = _normalize(a2 - (b1 * a2).sum(axis=-1, keepdims=True) * b1, xp)
    b3 = xp.linalg.cross(b1, b2)
    return xp.stack([b1, b2, b3], axis=-1)


def axis_angle_to_matrix(rotvec: Array) -> Array:
    """Rotation vectors ``(..., 3)`` (angle * axis, rad) -> ``(..., 3, 3)`` (Rodrigues, exact at 0)."""
    v = _as_array(rotvec)
    _check_last(v, (3,), "rotvec")
    xp = _xp(v)
    half = xp.linalg.norm(v, axis=-1, keepdims=True) / 2
    # sin(half)/(2*half) -> 1/2 at 0; use a Taylor expansion below 1e-4 to stay exact and smooth.
    small = half < 1e-4
    safe = xp.where(small, xp.ones_like(half), half)
    k = xp.where(small, 0.5 - half**2 / 12, xp.sin(safe) / (2 * safe))
    xyz = v * k
    q = xp.concatenate([xyz, xp.cos(half)], axis=-1)
    return quat_to_matrix(q)


def matrix_to_axis_angle(R: Array) -> Array:
    """``(..., 3, 3)`` -> rotation vectors ``(..., 3)`` with angle in ``[0, pi]``."""
    q = matrix_to_quat(R)
    xp = _xp(q)
    v, w = q[..., :3], q[..., 3:4]
    sin_half = xp.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2 * xp.arctan2(sin_half, w)
    small = sin_half < 1e-8
    safe = xp.where(small, xp.ones_like(sin_half), sin_half)
    scale = xp.where(small, 2.0 / xp.clip(w, 1e-12, None), angle / safe)
    return v * scale


def rotation_angle(R: Array) -> Array:
    """Geodesic angle ``(...)`` in ``[0, pi]`` of rotations ``(..., 3, 3)`` (e.g. of ``R1^T R2``)."""
    R = _as_array(R)
    _check_last(R, (3, 3), "R")
    xp = _xp(R)
    return xp.linalg.norm(matrix_to_axis_angle(R), axis=-1)


def apply_rotation(R: Array, v: Array) -> Array:
    """Rotate vectors ``v (..., 3)`` by ``R (..., 3, 3)`` (broadcasting): ``R @ v``."""
    R, v = _as_array(R), _as_array(v)
    _check_last(R, (3, 3), "R")
    _check_last(v, (3,), "v")
    return (R @ v[..., None])[..., 0]
