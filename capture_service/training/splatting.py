"""Differentiable forward splatting: render one camera's image into another camera through a
(predicted) depth map, for the self-supervised multi-view loss of Sterzentsenko et al.,
"Self-Supervised Deep Depth Denoising" (ICCV 2019).

Forward (source -> target) splatting rather than backward warping: backward warping needs the
target's depth, and the target depth is exactly what the network is predicting for another
view. Splatting instead pushes every source pixel through its own predicted depth, so the
gradient of the photometric error reaches the depth of the view that moved the pixel (through
the bilinear factors of where it landed, and through its depth weight).

Conventions (all functions; tensors batch first, float32 in training, any float dtype works):

- Camera coordinates: x right, y down, z forward, metres.
- Pixels: `(u, v)` = (column, row); the integer index is the pixel centre, i.e. pixel
  `(u, v)` has continuous coordinate `(u, v)` (OpenCV's convention, no half-pixel offset).
- Intrinsics `K` `(B, 3, 3)` = `[[fx, s, cx], [0, fy, cy], [0, 0, 1]]` in that convention.
- Poses: `T_b_a` `(B, 4, 4)` maps points from frame `a` to frame `b`: `p_b = R p_a + t`.
  `splat_view` takes `T_tgt_src` (source camera coordinates -> target camera coordinates);
  with camera-to-rig poses `P_i` it is `inv(P_tgt) @ P_src`.
- Depth is z (not ray length) in metres; 0 marks a missing measurement.
"""

from __future__ import annotations

import torch
from torch import Tensor

from capture_service.shapes import check_shape

__all__ = [
    "MIN_DEPTH_M",
    "deproject",
    "forward_splat",
    "fov_weights",
    "normalise",
    "project",
    "splat",
    "splat_view",
    "transform",
]

MIN_DEPTH_M = 1e-3  # points nearer than this to (or behind) the target camera are dropped


def _pixel_grid(height: int, width: int, like: Tensor) -> Tensor:
    """Homogeneous pixel centres `(1, 3, H*W)`: rows (u, v, 1), u fastest."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack((u, v, torch.ones_like(u))).reshape(1, 3, height * width)


def deproject(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-space points of a depth map.

    Args:
        depth: `(B, 1, H, W)` z in metres.
        K: `(B, 3, 3)` intrinsics.

    Returns:
        `(B, 3, H, W)` points `depth * K^-1 (u, v, 1)`; pixels of depth 0 give the origin.
    """
    b, _, h, w = depth.shape
    rays = torch.linalg.inv(K) @ _pixel_grid(h, w, depth)  # (B, 3, H*W), z component 1
    return rays.reshape(b, 3, h, w) * depth


def transform(points: Tensor, T: Tensor) -> Tensor:
    """Rigid transform `R p + t` of `(B, 3, H, W)` points by `(B, 4, 4)` `T`; `(B, 3, H, W)`."""
    b, _, h, w = points.shape
    flat = points.reshape(b, 3, h * w)
    return (T[:, :3, :3] @ flat + T[:, :3, 3:]).reshape(b, 3, h, w)


def project(points: Tensor, K: Tensor, min_depth: float = MIN_DEPTH_M) -> tuple[Tensor, Tensor]:
    """Pinhole projection.

    Args:
        points: `(B, 3, H, W)` camera-space points.
        K: `(B, 3, 3)` intrinsics of the camera they are expressed in.
        min_depth: z is clamped to this before dividing, so `uv` stays finite (and its
            gradient too) for points at or behind the camera; callers mask those with `z`.

    Returns:
        `uv` `(B, 2, H, W)` continuous pixel coordinates and `z` `(B, 1, H, W)` (unclamped).
    """
    b, _, h, w = points.shape
    z = points[:, 2:3]
    image = K @ points.reshape(b, 3, h * w)  # (B, 3, H*W) = (z u, z v, z)
    uv = image[:, :2] / z.reshape(b, 1, h * w).clamp(min=min_depth)
    return uv.reshape(b, 2, h, w), z


def splat(
    values: Tensor, uv: Tensor, weights: Tensor, out_hw: tuple[int, int]
) -> tuple[Tensor, Tensor]:
    """Forward bilinear splatting (unnormalised).

    Every source pixel adds `value * weight * f_k` to the 4 target pixels around its `uv`,
    `f_k` the bilinear factors (they sum to 1), and `weight * f_k` to `weight_sum`. Corners off
    the target image, pixels with non-finite `uv` and pixels of weight 0 add nothing. Divide
    `accum` by `weight_sum` (`normalise`) for the weighted average.

    Gradients flow to `values`, `weights` and, through the bilinear factors, to `uv` (the
    integer corner is piecewise constant, so the gradient wrt `uv` is that of the factors).

    Args:
        values: `(B, C, H, W)` source values (finite).
        uv: `(B, 2, H, W)` where each source pixel lands in the target, target pixels.
        weights: `(B, 1, H, W)` non-negative source weights.
        out_hw: target `(H', W')`.

    Returns:
        `accum` `(B, C, H', W')` and `weight_sum` `(B, 1, H', W')`.
    """
    b, c, h, w = values.shape
    h_out, w_out = out_hw
    n = h * w
    u, v = uv[:, 0].reshape(b, n), uv[:, 1].reshape(b, n)
    finite = torch.isfinite(u) & torch.isfinite(v)
    # off-image stand-in for non-finite coordinates; the clamp keeps floor() inside int64 and
    # only touches pixels whose four corners are all off the image anyway
    u = torch.where(finite, u, torch.full_like(u, -2.0)).clamp(-2.0, w_out + 1.0)
    v = torch.where(finite, v, torch.full_like(v, -2.0)).clamp(-2.0, h_out + 1.0)
    wts = torch.where(finite, weights.reshape(b, n), torch.zeros_like(u))
    u0, v0 = torch.floor(u.detach()), torch.floor(v.detach())
    fu, fv = u - u0, v - v0  # (B, N) in [0, 1); the only path from uv to the output
    col0, row0 = u0.long(), v0.long()

    indices, shares = [], []
    for du, dv, factor in (
        (0, 0, (1 - fu) * (1 - fv)),
        (1, 0, fu * (1 - fv)),
        (0, 1, (1 - fu) * fv),
        (1, 1, fu * fv),
    ):
        col, row = col0 + du, row0 + dv
        inside = (col >= 0) & (col < w_out) & (row >= 0) & (row < h_out)
        indices.append(torch.where(inside, row * w_out + col, torch.zeros_like(col)))
        shares.append(factor * wts * inside)
    index = torch.cat(indices, 1)  # (B, 4N) flat target pixel of each corner
    share = torch.cat(shares, 1)  # (B, 4N) weight * bilinear factor, 0 off the image

    src = values.reshape(b, c, n).repeat(1, 1, 4) * share[:, None]  # (B, C, 4N)
    accum = values.new_zeros(b, c, h_out * w_out).scatter_add(
        2, index[:, None].expand(b, c, 4 * n), src
    )
    weight_sum = share.new_zeros(b, 1, h_out * w_out).scatter_add(2, index[:, None], share[:, None])
    return accum.reshape(b, c, h_out, w_out), weight_sum.reshape(b, 1, h_out, w_out)


def normalise(accum: Tensor, weight_sum: Tensor, eps: float = 1e-8) -> Tensor:
    """`accum / weight_sum` where `weight_sum > eps`, exactly 0 elsewhere (no 0/0, no
    gradient blow-up where next to nothing landed)."""
    landed = weight_sum > eps
    return accum / torch.where(landed, weight_sum, torch.ones_like(weight_sum)) * landed


def fov_weights(K: Tensor, hw: tuple[int, int], power: float = 2.0) -> Tensor:
    """Radial confidence of each source pixel, `cos(theta)^power` `(B, 1, H, W)`.

    `theta` is the angle between the pixel's ray and the optical axis: 1 at the principal
    point, falling towards the borders and most in the corners, where lens distortion and
    the residual of its calibration (and the sensors' depth noise) are largest. The paper
    down-weights the periphery with a field-of-view term too (its code standardises a lens
    distortion ratio over the D415's 69.4° x 42.5° FoV); this is a simpler monotone stand-in
    that follows from the intrinsics alone. `power` 0 switches it off.
    """
    h, w = hw
    rays = torch.linalg.inv(K) @ _pixel_grid(h, w, K)  # (B, 3, H*W), z component 1
    cos_theta = 1.0 / torch.linalg.vector_norm(rays, dim=1, keepdim=True)
    return (cos_theta**power).reshape(K.shape[0], 1, h, w)


def forward_splat(
    src_values: Tensor,
    src_depth: Tensor,
    src_mask: Tensor,
    K_src: Tensor,
    K_tgt: Tensor,
    T_tgt_src: Tensor,
    out_hw: tuple[int, int],
    sigma_depth: float,
    fov_power: float = 2.0,
    min_depth: float = MIN_DEPTH_M,
) -> tuple[Tensor, Tensor]:
    """`splat_view` before normalisation: `(accum (B, C, H', W'), weight_sum (B, 1, H', W'))`.

    Several sources splat into one target by summing their `accum` and `weight_sum` before
    `normalise`, so the soft z-buffer arbitrates between views as well as within one.
    """
    sizes = check_shape("src_depth", src_depth, "B 1 H W")
    check_shape("src_values", src_values, "B * H W", sizes)
    check_shape("src_mask", src_mask, "B 1 H W", sizes)
    check_shape("K_src", K_src, "B 3 3", sizes)
    check_shape("K_tgt", K_tgt, "B 3 3", sizes)
    check_shape("T_tgt_src", T_tgt_src, "B 4 4", sizes)
    points = transform(deproject(src_depth, K_src), T_tgt_src)  # (B, 3, H, W) target camera
    uv, z = project(points, K_tgt, min_depth)
    in_front = z > min_depth
    weights = (
        torch.exp(-z.clamp(min=min_depth) / sigma_depth)
        * fov_weights(K_src, (src_depth.shape[-2], src_depth.shape[-1]), fov_power)
        * src_mask
        * in_front
    )
    return splat(src_values, uv, weights, out_hw)


def splat_view(
    src_values: Tensor,
    src_depth: Tensor,
    src_mask: Tensor,
    K_src: Tensor,
    K_tgt: Tensor,
    T_tgt_src: Tensor,
    out_hw: tuple[int, int],
    sigma_depth: float,
    fov_power: float = 2.0,
    min_depth: float = MIN_DEPTH_M,
    eps: float = 1e-8,
) -> tuple[Tensor, Tensor]:
    """Render a source view's values in a target camera through the source's depth.

    Each source pixel is deprojected with `src_depth` and `K_src`, moved to the target camera
    by `T_tgt_src` (source camera -> target camera coordinates), projected with `K_tgt` and
    bilinearly splatted with weight

        w = exp(-z_tgt / sigma_depth) * cos(theta_src)^fov_power * src_mask

    `z_tgt` is the point's depth in the target camera. The exponential is a soft z-buffer:
    where surfaces overlap after projection, the normalised average leans towards the nearer
    one, and nothing has to be sorted, so it stays differentiable. The paper's form is
    `exp(-2 z / d_max)` with `d_max` the depth clip of its training (3 m in its train.py; z
    clamped to [0.11, 6.4] m), i.e. `sigma_depth = d_max / 2` = 1.5 m. That is a mild
    preference (a surface 1 m nearer gets e^(2/3) ≈ 1.9 times the weight); a smaller sigma
    makes the buffer harder. Points with `z_tgt <= min_depth` (behind the target) are dropped.

    Args:
        src_values: `(B, C, H, W)` what to render (IR or colour in [0, 1]; any features).
        src_depth: `(B, 1, H, W)` source depth in metres (the prediction during training).
        src_mask: `(B, 1, H, W)` 1 where the source depth is valid, else 0.
        K_src, K_tgt: `(B, 3, 3)` intrinsics.
        T_tgt_src: `(B, 4, 4)` source camera -> target camera.
        out_hw: target image size `(H', W')`.
        sigma_depth: soft z-buffer scale in metres.
        fov_power: exponent of the radial confidence `fov_weights`; 0 turns it off.
        eps: accumulated weight below which a target pixel counts as empty.

    Returns:
        `warped` `(B, C, H', W')`, the weighted average of what landed (0 where nothing did),
        and `confidence` `(B, 1, H', W')`, the raw accumulated weight (not normalised; 0
        where nothing landed). Its scale follows the depth and FoV weights (about
        `exp(-z/sigma)` per covering source pixel), so mask with a small threshold, not 1.
    """
    accum, weight_sum = forward_splat(
        src_values,
        src_depth,
        src_mask,
        K_src,
        K_tgt,
        T_tgt_src,
        out_hw,
        sigma_depth,
        fov_power,
        min_depth,
    )
    return normalise(accum, weight_sum, eps), weight_sum
