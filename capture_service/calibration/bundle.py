"""The joint refinement: every camera pose and every board pose together, minimising the
reprojection error of all corners in all cameras (bundle adjustment with the board as the
known structure; Huber-weighted residuals)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.calibration.se3 import apply_increment, skew

__all__ = ["HUBER_PX", "BoardView", "Progress", "project", "refine"]

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]
# progress(stage, done, total): stage "detect" once per frame set read (total None: the frames
# are a stream), then "refine" once per iteration of the joint refinement (total: the most
# iterations it takes)
Progress = Callable[[str, int, int | None], None]

HUBER_PX = 1.0  # residuals beyond this count linearly in the joint refinement (outliers)


@dataclass
class BoardView:
    """One camera's sight of the board in one frame set."""

    frame: int
    camera: str
    ids: I32
    uv: F64  # (N, 2) detected corners
    K: F64
    dist: F64
    T_camera_board: F64  # from this view alone


def _huber(e: F64) -> tuple[F64, float]:
    """IRLS weights for residual norms `e` and the Huber cost (k = HUBER_PX)."""
    k = HUBER_PX
    w = np.where(e <= k, 1.0, k / np.maximum(e, 1e-300))
    cost = float(np.sum(np.where(e <= k, 0.5 * e * e, k * (e - 0.5 * k))))
    return w, cost


def project(view: BoardView, X: F64, T_cam_ref: F64, T_ref_board: F64) -> tuple[F64, F64]:
    """Predicted corners `(N, 2)` and d(pixel)/d(point in camera frame) `(N, 2, 3)`."""
    T = T_cam_ref @ T_ref_board
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))
    uv, jac = cv2.projectPoints(X, rvec, np.ascontiguousarray(T[:3, 3]), view.K, view.dist)
    # the derivative by the translation is the derivative by the camera-frame point
    return (
        np.asarray(uv, np.float64).reshape(-1, 2),
        np.asarray(jac[:, 3:6], np.float64).reshape(-1, 2, 3),
    )


def _cost(
    views: list[BoardView], X: F64, T_cam_ref: dict[str, F64], T_ref_board: dict[int, F64]
) -> float:
    total = 0.0
    for v in views:
        uv, _ = project(v, X[v.ids], T_cam_ref[v.camera], T_ref_board[v.frame])
        total += _huber(np.linalg.norm(uv - v.uv, axis=1))[1]
    return total


def refine(
    views: list[BoardView],
    X: F64,
    reference: str,
    T_cam_ref: dict[str, F64],
    T_ref_board: dict[int, F64],
    progress: Progress | None,
    max_iterations: int = 60,
) -> tuple[dict[str, F64], dict[int, F64], int]:
    """Bundle adjustment of the camera poses (T_camera_reference; the reference's is the
    identity and stays so) and the board poses (T_reference_board per frame set) over all
    views: Levenberg-Marquardt on Huber-weighted reprojection errors, with left increments
    exp(delta) * T (no singular rotation parameters), solved by eliminating the board poses
    (the Schur complement), so that the cost grows with the number of frame sets, not with
    its cube."""
    cams = [c for c in T_cam_ref if c != reference]
    cam_index = {c: i for i, c in enumerate(cams)}
    frames = sorted(T_ref_board)
    nc = len(cams)
    lam = 1e-3
    cost = _cost(views, X, T_cam_ref, T_ref_board)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        if progress is not None:
            progress("refine", iterations, max_iterations)
        H_cc = np.zeros((6 * nc, 6 * nc))
        g_c = np.zeros(6 * nc)
        H_ff = {f: np.zeros((6, 6)) for f in frames}
        g_f = {f: np.zeros(6) for f in frames}
        H_cf: dict[tuple[int, int], F64] = {}
        for v in views:
            Xv = X[v.ids]
            Tc, Tf = T_cam_ref[v.camera], T_ref_board[v.frame]
            uv, J_P = project(v, Xv, Tc, Tf)
            r = uv - v.uv  # (N, 2)
            w, _ = _huber(np.linalg.norm(r, axis=1))
            Y = Xv @ Tf[:3, :3].T + Tf[:3, 3]  # corners in the reference frame
            # the board's increment moves Y by w x Y + v, seen through the camera's rotation
            dP_df = np.concatenate(
                [-Tc[:3, :3] @ skew(Y), np.broadcast_to(Tc[:3, :3], (len(Y), 3, 3))], axis=2
            )
            J_f = J_P @ dP_df  # (N, 2, 6)
            H_ff[v.frame] += np.einsum("n,nki,nkj->ij", w, J_f, J_f)
            g_f[v.frame] += np.einsum("n,nki,nk->i", w, J_f, r)
            if v.camera == reference:
                continue
            P = Y @ Tc[:3, :3].T + Tc[:3, 3]
            dP_dc = np.concatenate([-skew(P), np.broadcast_to(np.eye(3), (len(P), 3, 3))], axis=2)
            J_c = J_P @ dP_dc
            i = cam_index[v.camera]
            sl = slice(6 * i, 6 * i + 6)
            H_cc[sl, sl] += np.einsum("n,nki,nkj->ij", w, J_c, J_c)
            g_c[sl] += np.einsum("n,nki,nk->i", w, J_c, r)
            H_cf[(i, v.frame)] = H_cf.get((i, v.frame), 0.0) + np.einsum(
                "n,nki,nkj->ij", w, J_c, J_f
            )
        by_frame: dict[int, list[int]] = {f: [] for f in frames}
        for i, f in H_cf:
            by_frame[f].append(i)
        while True:
            # Marquardt's damping, scaled per parameter; the Schur complement over frames
            S = H_cc + lam * np.diag(np.diag(H_cc)) + 1e-12 * np.eye(6 * nc)
            rhs = -g_c.copy()
            D_inv = {}
            for f in frames:
                D = H_ff[f] + lam * np.diag(np.diag(H_ff[f])) + 1e-12 * np.eye(6)
                D_inv[f] = np.linalg.inv(D)
                for i in by_frame[f]:
                    B_i = H_cf[(i, f)]
                    rhs[6 * i : 6 * i + 6] += B_i @ D_inv[f] @ g_f[f]
                    for j in by_frame[f]:
                        S[6 * i : 6 * i + 6, 6 * j : 6 * j + 6] -= B_i @ D_inv[f] @ H_cf[(j, f)].T
            delta_c = np.asarray(np.linalg.solve(S, rhs) if nc else np.zeros(0), np.float64)
            new_cam = dict(T_cam_ref)
            for c, i in cam_index.items():
                new_cam[c] = apply_increment(T_cam_ref[c], delta_c[6 * i : 6 * i + 6])
            new_board = {}
            step = float(np.max(np.abs(delta_c))) if nc else 0.0
            for f in frames:
                b = -g_f[f]
                for i in by_frame[f]:
                    b = b - H_cf[(i, f)].T @ delta_c[6 * i : 6 * i + 6]
                delta_f = D_inv[f] @ b
                step = max(step, float(np.max(np.abs(delta_f))))
                new_board[f] = apply_increment(T_ref_board[f], delta_f)
            new_cost = _cost(views, X, new_cam, new_board)
            if new_cost <= cost:
                converged = cost - new_cost <= 1e-12 * max(cost, 1e-30) or step < 1e-12
                T_cam_ref, T_ref_board, cost = new_cam, new_board, new_cost
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
            if lam > 1e8:  # no step lowers the cost any more: a minimum
                converged = True
                break
        if converged:
            break
    return T_cam_ref, T_ref_board, iterations
