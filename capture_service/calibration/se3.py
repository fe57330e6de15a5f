"""Rigid transforms as 4x4 matrices (metres): composing, inverting, averaging, comparing."""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

__all__ = [
    "apply_increment",
    "difference",
    "from_rt",
    "inverse",
    "mean_pose",
    "orthonormal",
    "skew",
]

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]


def from_rt(R: F64, t: F64) -> F64:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def inverse(T: F64) -> F64:
    R, t = T[:3, :3], T[:3, 3]
    return from_rt(R.T, -R.T @ t)


def _nearest_rotation(M: F64) -> F64:
    """The rotation nearest to `M` (Frobenius norm): orthonormal to rounding error."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    return np.asarray(U @ D @ Vt, np.float64)


def orthonormal(T: F64) -> F64:
    return from_rt(_nearest_rotation(T[:3, :3]), T[:3, 3])


def _angle_deg(R: F64) -> float:
    """The rotation angle of R, in degrees (accurate for small angles too)."""
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(R))
    return math.degrees(float(np.linalg.norm(rvec)))


def difference(A: F64, B: F64) -> tuple[float, float]:
    """How far pose B is from pose A: (rotation degrees, translation millimetres)."""
    return _angle_deg(A[:3, :3].T @ B[:3, :3]), 1000.0 * float(np.linalg.norm(A[:3, 3] - B[:3, 3]))


def mean_pose(poses: list[F64]) -> F64:
    """A robust mean of rigid transforms: the chordal mean, again over the estimates within
    three times the median distance of it (one bad frame should not pull it)."""
    Ts = np.asarray(poses)

    def mean(sel: npt.NDArray[np.bool_]) -> F64:
        return from_rt(_nearest_rotation(Ts[sel, :3, :3].sum(axis=0)), Ts[sel, :3, 3].mean(axis=0))

    keep = np.ones(len(Ts), bool)
    first = mean(keep)
    if len(Ts) >= 4:
        # a rotation difference of 1 degree weighs like 10 mm at these ranges
        dev = np.array([rot + trans / 10.0 for rot, trans in (difference(first, T) for T in Ts)])
        keep = dev <= max(3.0 * float(np.median(dev)), 1e-9)
        return mean(keep)
    return first


def skew(v: F64) -> F64:
    """Cross-product matrices of vectors `(..., 3)`: skew(a) @ b = a x b."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def apply_increment(T: F64, delta: F64) -> F64:
    """exp(delta) * T for a left increment delta = (rotation vector, translation)."""
    dR, _ = cv2.Rodrigues(np.ascontiguousarray(delta[:3]))
    return from_rt(dR @ T[:3, :3], dR @ T[:3, 3] + delta[3:])
