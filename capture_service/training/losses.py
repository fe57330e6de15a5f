"""The self-supervised multi-view loss of Sterzentsenko et al., "Self-Supervised Deep Depth
Denoising" (ICCV 2019), and its parts.

No clean depth anywhere: the denoised depth of each view is judged by how well it re-renders
the *other* views' IR images into this one (photometric term), by how far it strays from the
raw input (depth term, BerHu) and by how smooth its surface is (normal term).

    L = λ_P L_P + λ_D L_D + λ_N L_N,   λ_P = 0.85, λ_D = 0.1, λ_N = 0.05

are the defaults of the paper's training script (VCL3D/DeepDepthDenoising `train.py`:
`--photo_w 0.85`, `--depth_reg_w 0.1`, `--normal_reg_w 0.05`), as are the photometric mixing
α = 0.85 (`robust_photometric_supervision_splat`), the Charbonnier ε² = 0.2, BerHu's
c = max|r| / 5 and the 3 m depth clip behind the soft z-buffer's scale.

Shapes: images, depths and masks are `(B, C, H, W)` (C = 1 for depth and masks); masks are 1
for pixels that count and 0 for ignored ones, and every masked mean divides by the number of
counted pixels (times channels), so the scale does not depend on how much is masked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from capture_service.training.splatting import deproject, forward_splat, normalise

__all__ = [
    "BERHU_C_FRACTION",
    "CHARBONNIER_EPS",
    "DEPTH_MAX_M",
    "PHOTO_ALPHA",
    "SSIM_C1",
    "SSIM_C2",
    "SSIM_WINDOW",
    "SelfSupervisedLoss",
    "berhu",
    "charbonnier",
    "normal_loss",
    "normal_smoothness_loss",
    "normals_from_depth",
    "photometric_loss",
    "ssim",
    "ssim_loss",
]

CHARBONNIER_EPS = math.sqrt(0.2)  # the paper's code: sqrt(x² + 0.2) - sqrt(0.2)
SSIM_C1 = 0.01**2  # (k1 L)², k1 = 0.01, dynamic range L = 1 (images in [0, 1]); Wang et al. 2004
SSIM_C2 = 0.03**2  # (k2 L)², k2 = 0.03
SSIM_WINDOW = 5  # the paper's photometric SSIM window (5x5; a Gaussian there, a box here)
PHOTO_ALPHA = 0.85  # weight of the SSIM term in the photometric loss
BERHU_C_FRACTION = 0.2  # c = 0.2 max|r|, Laina et al. 2016 and the paper's code
DEPTH_MAX_M = 3.0  # the paper's training depth clip; the soft z-buffer uses sigma = d_max / 2


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of `x` `(B, C, H, W)` over pixels where `mask` `(B, 1, H, W)` is non-zero, mask
    values as weights; 0 (not NaN) when nothing is counted."""
    weight = mask.expand_as(x)
    return (x * weight).sum() / weight.sum().clamp(min=1.0)


def charbonnier(pred: Tensor, target: Tensor, mask: Tensor, eps: float = CHARBONNIER_EPS) -> Tensor:
    """Masked mean of `sqrt((p - t)² + ε²) - ε`, a smooth L1.

    The `- ε` offset (also in the paper's code) makes identical inputs cost exactly 0 and
    does not change the gradient. The paper's ε² = 0.2 (ε ≈ 0.45) is large for [0, 1]
    intensities: the term is nearly quadratic below ~0.3 and L1-like only for gross errors
    (occlusions, specularities), which the SSIM term and the mask have to deal with anyway.
    """
    error = torch.sqrt((pred - target) ** 2 + eps**2) - eps
    return _masked_mean(error, mask)


def _local_mean(x: Tensor, window: int) -> Tensor:
    pad = window // 2
    return F.avg_pool2d(F.pad(x, (pad, pad, pad, pad), mode="reflect"), window, stride=1)


def ssim(
    x: Tensor, y: Tensor, window: int = SSIM_WINDOW, c1: float = SSIM_C1, c2: float = SSIM_C2
) -> Tensor:
    """Per-pixel SSIM map `(B, C, H, W)` of images in [0, 1].

    Local means, variances and covariance over a `window` x `window` box (avg_pool, stride 1,
    reflect padding so the map keeps the input size and the borders see no artificial
    zeros), then Wang et al.'s `(2 μx μy + C1)(2 σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))`
    with C1 = (0.01 L)², C2 = (0.03 L)², L = 1. 1 where the images agree locally, towards 0
    (or below) where they don't. `window` must be odd and smaller than H and W.
    """
    if window % 2 != 1:
        raise ValueError(f"window must be odd, got {window}")
    c = x.shape[1]
    stats = _local_mean(torch.cat((x, y, x * x, y * y, x * y), 1), window)
    mu_x, mu_y, xx, yy, xy = torch.split(stats, c, dim=1)
    var_x = xx - mu_x * mu_x
    var_y = yy - mu_y * mu_y
    cov = xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * cov + c2)
    den = (mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2)
    return num / den


def ssim_loss(x: Tensor, y: Tensor, mask: Tensor, window: int = SSIM_WINDOW) -> Tensor:
    """Masked mean of `(1 - SSIM) / 2`, clamped to [0, 1].

    Both images are zeroed under the mask *before* filtering (as the paper masks both the
    splatted and the target image), so values at ignored pixels cannot leak into a counted
    pixel's window: they change nothing.
    """
    dissimilarity = ((1 - ssim(x * mask, y * mask, window)) / 2).clamp(0.0, 1.0)
    return _masked_mean(dissimilarity, mask)


def photometric_loss(
    warped: Tensor,
    target: Tensor,
    mask: Tensor,
    alpha: float = PHOTO_ALPHA,
    eps: float = CHARBONNIER_EPS,
    window: int = SSIM_WINDOW,
) -> Tensor:
    """`(1 - α) charbonnier + α ssim_loss`, α = 0.85 as in the paper.

    The structural (SSIM) term dominates: it is insensitive to the per-camera gain and
    exposure differences between the IR images, which a pure intensity term would try to
    explain with depth. (The paper's code further passes the SSIM map through a Tukey
    penalty; that is left out here: `(1 - SSIM) / 2` is used as is.)
    """
    return (1 - alpha) * charbonnier(warped, target, mask, eps) + alpha * ssim_loss(
        warped, target, mask, window
    )


def berhu(pred: Tensor, target: Tensor, mask: Tensor, c: float | Tensor | None = None) -> Tensor:
    """Masked mean of the reverse Huber (BerHu) penalty of `r = pred - target`:

        |r|                  for |r| <= c
        (r² + c²) / (2c)     for |r| >  c

    L1 near zero (keeps small corrections cheap, so the network may move away from the noisy
    input), quadratic for large residuals (penalises gross departures); continuous with
    continuous slope at c. By default `c = 0.2 max|r|` over the counted pixels of the whole
    batch, detached (Laina et al. 2016; the paper's code takes max|r| / 5).
    """
    residual = (pred - target).abs()
    if c is None:
        counted = residual.detach() * (mask > 0)
        c = BERHU_C_FRACTION * counted.max()
    c_t = torch.as_tensor(c, dtype=residual.dtype, device=residual.device).clamp(min=1e-12)
    quadratic = (residual * residual + c_t * c_t) / (2 * c_t)
    return _masked_mean(torch.where(residual <= c_t, residual, quadratic), mask)


def normals_from_depth(
    depth: Tensor, K: Tensor, mask: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Unit surface normals of a depth map.

    `n = (p[v+1, u] - p[v, u]) x (p[v, u+1] - p[v, u])`, normalised, from the deprojected
    points `p`: with x right, y down, z forward this points towards the camera (a
    fronto-parallel plane gives (0, 0, -1)).

    Args:
        depth: `(B, 1, H, W)` metres.
        K: `(B, 3, 3)` intrinsics.
        mask: `(B, 1, H, W)` validity; `depth > 0` by default.

    Returns:
        normals `(B, 3, H, W)` (0 where invalid) and validity `(B, 1, H, W)` float: 1 where
        the pixel and its right and lower neighbours are all valid (so never in the last row
        or column).
    """
    valid = depth > 0 if mask is None else (mask > 0) & (depth > 0)
    points = deproject(depth, K)  # (B, 3, H, W)
    dx = points[:, :, :-1, 1:] - points[:, :, :-1, :-1]  # (B, 3, H-1, W-1) to the right
    dy = points[:, :, 1:, :-1] - points[:, :, :-1, :-1]  # (B, 3, H-1, W-1) downwards
    normals = F.normalize(torch.linalg.cross(dy, dx, dim=1), dim=1, eps=1e-12)
    ok = valid[:, :, :-1, :-1] & valid[:, :, :-1, 1:] & valid[:, :, 1:, :-1]
    ok_f = F.pad(ok.to(depth.dtype), (0, 1, 0, 1))
    return F.pad(normals, (0, 1, 0, 1)) * ok_f, ok_f


def normal_loss(pred_depth: Tensor, ref_depth: Tensor, K: Tensor, mask: Tensor) -> Tensor:
    """Masked mean of `1 - cos` between the normals of `pred_depth` and of `ref_depth`, over
    pixels where both have valid normals and `mask` is set.

    A consistency term against a reference surface (the input depth, or a smoothed input).
    NOT the paper's surface term, which needs no reference (`normal_smoothness_loss`); it is
    here for experiments with a reference, `SelfSupervisedLoss(surface="reference")`.
    """
    n_pred, ok_pred = normals_from_depth(pred_depth, K, mask)
    n_ref, ok_ref = normals_from_depth(ref_depth, K, mask)
    cos = (n_pred * n_ref).sum(1, keepdim=True)  # (B, 1, H, W)
    return _masked_mean(1 - cos, ok_pred * ok_ref)


_NEIGHBOURS = tuple((dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1) if (dv, du) != (0, 0))


def normal_smoothness_loss(depth: Tensor, K: Tensor, mask: Tensor) -> Tensor:
    """The paper's surface smoothness prior: masked mean over pixels of
    `1 - mean_q cos(n_p, n_q)`, q over the valid normals of the 8-neighbourhood of p.

    Zero for any plane, positive where the surface bends or is noisy; it needs only the
    prediction. The paper's code takes |cos|; here the signed cosine is used, so a normal
    flipped by a fold costs 2 rather than 0 (normals from one depth map are consistently
    oriented towards the camera, so a flip is always an artefact).
    """
    normals, ok = normals_from_depth(depth, K, mask)
    h, w = depth.shape[-2], depth.shape[-1]
    padded_n = F.pad(normals, (1, 1, 1, 1))
    padded_ok = F.pad(ok, (1, 1, 1, 1))
    cos_sum = torch.zeros_like(ok)
    count = torch.zeros_like(ok)
    for dv, du in _NEIGHBOURS:
        n_q = padded_n[:, :, 1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
        ok_q = padded_ok[:, :, 1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
        cos_sum = cos_sum + (normals * n_q).sum(1, keepdim=True) * ok_q
        count = count + ok_q
    counted = ok * (count > 0)
    mean_cos = cos_sum / count.clamp(min=1.0)
    return _masked_mean(1 - mean_cos, counted)


@dataclass(frozen=True)
class SelfSupervisedLoss:
    """The paper's training loss for one synchronised multi-view set of V >= 2 cameras.

    Every view in turn is the target: the IR images of all other views are splatted into it
    through their own *predicted* depths (`forward_splat`, soft z-buffer with
    `sigma = depth_max / 2`, radial FoV weights), summed over sources and normalised, and
    compared with the target's IR (`photometric_loss`) where the target depth mask is set and
    something landed (accumulated weight > `min_confidence`); per-target losses are averaged.
    The depth term is BerHu between prediction and input over the input masks; the normal
    term is the surface smoothness prior of the prediction (`surface="smoothness"`, the
    paper's) or `normal_loss` against the input depth (`surface="reference"`).

    Default weights from the paper's training script (VCL3D/DeepDepthDenoising train.py):
    λ_P = 0.85 (`--photo_w`), λ_D = 0.1 (`--depth_reg_w`), λ_N = 0.05 (`--normal_reg_w`).

    Ablations by the boolean flags `photometric`, `depth`, `normal` (which terms are on): P
    (`depth=False, normal=False`), P+D (`normal=False`), P+D+N (all, default); a plain
    autoencoder reproducing its input is D alone (`photometric=False, normal=False`). A
    disabled term is neither computed nor returned.
    """

    photometric: bool = True
    depth: bool = True
    normal: bool = True
    w_photometric: float = 0.85
    w_depth: float = 0.1
    w_normal: float = 0.05
    alpha: float = PHOTO_ALPHA
    charbonnier_eps: float = CHARBONNIER_EPS
    ssim_window: int = SSIM_WINDOW
    depth_max: float = DEPTH_MAX_M
    fov_power: float = 2.0
    # below this accumulated splat weight a target pixel counts as empty: one source pixel
    # contributes about exp(-2 z / d_max) cos²θ ≈ 0.1-0.5, times its bilinear share
    min_confidence: float = 1e-3
    surface: Literal["smoothness", "reference"] = "smoothness"
    # which pixels the photometric term scores: where the sources land when splatted with the
    # *input* depth (fixed, without gradient), or where they land with the prediction. With
    # "prediction" the network can lower the term by moving hard pixels out of the overlap:
    # measured on the mock rig, the depth drifted 10 cm from the input within 25 steps.
    visibility: Literal["input", "prediction"] = "input"

    def __call__(
        self,
        pred_depth: Tensor,
        input_depth: Tensor,
        mask: Tensor,
        ir: Tensor,
        K: Tensor,
        cam_to_rig: Tensor,
    ) -> dict[str, Tensor]:
        """Losses of one multi-view set.

        Args:
            pred_depth: `(V, 1, H, W)` the network's depths, metres.
            input_depth: `(V, 1, H, W)` the raw depths it was given.
            mask: `(V, 1, H, W)` 1 where the input depth is valid (and within range).
            ir: `(V, 1, H, W)` IR (or any C-channel) images in [0, 1], registered to depth.
            K: `(V, 3, 3)` intrinsics.
            cam_to_rig: `(V, 4, 4)` camera -> rig poses, metres.

        Returns:
            scalar tensors: `total` (the weighted sum) and the unweighted enabled terms
            among `photometric`, `depth`, `normal`.
        """
        if not (self.photometric or self.depth or self.normal):
            raise ValueError("SelfSupervisedLoss needs at least one enabled term")
        # The geometry must stay float32 under a caller's bf16 autocast: bfloat16 keeps 8
        # significant bits, so a pixel coordinate near 300 lands up to 2 px off and the
        # photometric term of the true depth triples (measured: 0.061 -> 0.219).
        with torch.autocast(device_type=pred_depth.device.type, enabled=False):
            pred_depth, input_depth, mask, ir, K, cam_to_rig = (
                t.float() for t in (pred_depth, input_depth, mask, ir, K, cam_to_rig)
            )
            return self._terms(pred_depth, input_depth, mask, ir, K, cam_to_rig)

    def _terms(
        self,
        pred_depth: Tensor,
        input_depth: Tensor,
        mask: Tensor,
        ir: Tensor,
        K: Tensor,
        cam_to_rig: Tensor,
    ) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {}
        total = pred_depth.new_zeros(())
        if self.photometric:
            out["photometric"] = self._photometric(pred_depth, input_depth, mask, ir, K, cam_to_rig)  # fmt: skip
            total = total + self.w_photometric * out["photometric"]
        if self.depth:
            out["depth"] = berhu(pred_depth, input_depth, mask)
            total = total + self.w_depth * out["depth"]
        if self.normal:
            if self.surface == "smoothness":
                out["normal"] = normal_smoothness_loss(pred_depth, K, mask)
            else:
                out["normal"] = normal_loss(pred_depth, input_depth, K, mask)
            total = total + self.w_normal * out["normal"]
        out["total"] = total
        return out

    def _photometric(
        self,
        pred_depth: Tensor,
        input_depth: Tensor,
        mask: Tensor,
        ir: Tensor,
        K: Tensor,
        cam_to_rig: Tensor,
    ) -> Tensor:
        views = pred_depth.shape[0]
        if views < 2:
            raise ValueError(f"the photometric term needs at least 2 views, got {views}")
        h, w = pred_depth.shape[-2], pred_depth.shape[-1]
        # all ordered (source, target) pairs as one batch of V (V - 1) splats
        pairs = [(s, t) for t in range(views) for s in range(views) if s != t]
        src = torch.tensor([s for s, _ in pairs], device=pred_depth.device)
        tgt = torch.tensor([t for _, t in pairs], device=pred_depth.device)
        T_tgt_src = torch.linalg.inv(cam_to_rig[tgt]) @ cam_to_rig[src]  # (P, 4, 4)
        accum, weight_sum = forward_splat(
            ir[src],
            pred_depth[src],
            mask[src],
            K[src],
            K[tgt],
            T_tgt_src,
            (h, w),
            sigma_depth=self.depth_max / 2,
            fov_power=self.fov_power,
        )
        # every source's contribution to a target summed before normalising
        accum = ir.new_zeros(views, ir.shape[1], h, w).index_add(0, tgt, accum)
        weight_sum = ir.new_zeros(views, 1, h, w).index_add(0, tgt, weight_sum)
        warped = normalise(accum, weight_sum, self.min_confidence)  # (V, C, H, W)
        if self.visibility == "input":
            with torch.no_grad():
                _, ref_weight = forward_splat(
                    ir[src], input_depth[src], mask[src], K[src], K[tgt], T_tgt_src, (h, w),
                    sigma_depth=self.depth_max / 2, fov_power=self.fov_power,
                )  # fmt: skip
                landed = ir.new_zeros(views, 1, h, w).index_add(0, tgt, ref_weight)
        else:
            landed = weight_sum
        photo_mask = mask * (landed > self.min_confidence)
        per_target = [
            photometric_loss(
                warped[t : t + 1],
                ir[t : t + 1],
                photo_mask[t : t + 1],
                self.alpha,
                self.charbonnier_eps,
                self.ssim_window,
            )
            for t in range(views)
        ]
        return torch.stack(per_target).mean()
