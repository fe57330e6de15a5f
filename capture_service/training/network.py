"""The partial-convolution U-Net of Sterzentsenko et al., "Self-Supervised Deep Depth
Denoising" (ICCV 2019), with partial convolutions after Liu et al. (ECCV 2018).

Every convolution sees only valid pixels: it convolves x·m, rescales by window / sum(m) where
sum(m) > 0, outputs zero elsewhere and passes on the mask (sum(m) > 0). The mask starts as
"depth > 0" and is carried layer by layer as an explicit argument: the modules hold no state
between calls, so one model exports to ONNX and serves several threads.

Shapes: depth and mask are `(N, 1, H, W)` with H and W multiples of 8 (`DenoiserNet` pads and
crops other sizes).

`DenoiserNet` wraps the U-Net in one of three forms (`FORMS`):

- `direct`, the paper's: the network's output is the depth.
- `residual`: `depth + mask · s · f(depth / s, mask)`, s the image's mean valid depth, the
  output layer initialised to zero, so that an untrained model is the identity and one model
  serves 0.3-4 m.
- `filtered`: an edge-aware weighted mean over valid pixels (`edge_aware_mean`) runs inside
  the graph, and the network learns a correction on top of it: per pixel, gates on the
  differences to its 24 neighbours in the filtered image (which can move a flying pixel onto
  the surface beside it, whatever the size of the jump) plus a small residual. Its output
  layer starts at zero too, so an untrained model is the filter: never worse than a good
  classical filter, and the input's precision is kept wherever the correction is small.
- `chain`: a classical chain runs inside the graph (`classical_chain`: an edge-stopping
  smoother in the disparity domain that only ever averages adjacent valid pixels, so never
  across an invalid gap) beside a masked 3x3 median (`masked_median3`, which puts flying
  pixels back but, applied everywhere, moves true pixels beside depth edges onto the other
  side). The network sees the input, the chain, the median and how far each pixel is from
  an invalid one, and outputs gates on the differences to the 8 neighbours of the chain,
  blends towards the input (detail the smoother flattens) and towards the median (flying
  pixels), and a residual; all start at zero, so an untrained model is the chain.
- `guarded`: the chain form with a fixed rule on its output (`edge_guard`): at a depth edge,
  a pixel that agrees with a valid neighbour (within 2 % of its depth) is a measurement of
  its own surface, not a flying pixel, and stays within that much of the smoothed depth.
  Snapping such a pixel to the other side costs the whole depth jump; without the rule the
  network learned to move every edge pixel. Unsupported edge pixels (flying ones) and
  everything off edges get the network's correction as in `chain`. Same weights as `chain`.
- `fast`: the same idea at a fraction of the cost, for every frame of a rig on a few CPU
  cores. Each 2x2 block's valid pixels give their median disparity, smoothed
  there (`FAST_PASSES` passes of the chain's smoother); a small network of plain
  convolutions (`QuarterUNet`) at a quarter of the resolution and below corrects that
  half-resolution estimate. Full resolution comes back by an edge-aware upsampling: each
  pixel takes a softmax-weighted mean of the four half-resolution estimates around it
  (its own block and the three towards its corner), weighted by how close each is to the
  pixel's own disparity and by the network's logits, then keeps a learned share of its
  own measurement. So an edge stays where the input puts it, and an invalid pixel stays
  invalid. The network's output layer starts at zero: untrained, the form is the
  half-resolution smoother upsampled that way.

`DenoiserNet.forward` takes the width of the frame a training crop was cut from: the chain
forms' smoother works in disparity pixels, which scale with the frame's width, and a crop
must see the smoother the whole frame gets.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "CHAIN_PASSES",
    "CHAIN_RIM_LEVELS",
    "CHAIN_SIGMA_PX",
    "D415_FB_PER_WIDTH",
    "FAST_PASSES",
    "FILTER_PASSES",
    "FILTER_RADIUS",
    "FILTER_RANGE",
    "FORMS",
    "GUARD_AGREE",
    "GUARD_EDGE_SPAN",
    "MULTIPLE",
    "RESIDUAL_SCALE",
    "SORT9",
    "DenoiserNet",
    "Fuse",
    "PartialBlock",
    "PartialConv2d",
    "PartialResidual",
    "PartialUNet",
    "QuarterUNet",
    "classical_chain",
    "count_macs",
    "count_parameters",
    "disparity_smooth",
    "edge_aware_mean",
    "edge_guard",
    "erosions",
    "masked_median3",
    "neighbours",
    "partial_conv2d",
    "smooth_disparity",
    "window",
    "window3",
]

MULTIPLE = 8  # three stride-2 stages
FORMS = ("direct", "residual", "filtered", "chain", "guarded", "fast")
RESIDUAL_SCALE = 0.02  # a correction output of 1 moves the depth by 2 % of the mean depth
FILTER_RADIUS = 2  # the filter's and the gates' 5x5 window
FILTER_RANGE = 0.02  # the filter's range weight: depth differences relative to the depth
FILTER_PASSES = 2
# the chain form's classical base (see `classical_chain`)
CHAIN_PASSES = 8  # 3x3 edge-stopping passes in the disparity domain
CHAIN_SIGMA_PX = 0.25  # their range scale, in disparity pixels
CHAIN_RIM_LEVELS = 3  # distance-to-invalid channels: valid after 1, 2, 3 erosions
# the guarded form's rule (see `edge_guard`)
GUARD_AGREE = 0.02  # a neighbour within this share of the depth agrees with the pixel
GUARD_EDGE_SPAN = 0.04  # a valid 3x3 depth range above this share of the depth is an edge
FAST_MULTIPLE = 16  # 2x2 blocks, then the network's quarter resolution and two stride-2 stages
FAST_PASSES = 2  # the fast form's smoother passes, at half resolution
FAST_FEATURES = 13  # the network's input channels (`_quarter_features`)
FAST_OUTPUTS = 7  # a disparity residual, 4 candidate logits, a log range scale, a keep logit
FAST_KEEP_BIAS = -2.0  # the untrained form keeps sigmoid(-2) = 12 % of each measurement
# f · baseline of a D415 at width W: f = W / (2 tan(HFOV / 2)), HFOV 65 deg, baseline 55 mm
D415_FB_PER_WIDTH = 0.055 / (2 * 0.6371)


def partial_conv2d(
    x: Tensor, mask: Tensor, weight: Tensor, stride: int = 1, padding: int = 0
) -> tuple[Tensor, Tensor]:
    """Partial convolution without bias.

    Args:
        x: `(N, C_in, H, W)` features.
        mask: `(N, 1, H, W)` validity, 1 or 0.
        weight: `(C_out, C_in, k, k)`.

    Returns:
        `(N, C_out, H', W')` features, zero where the window held no valid pixel, and the
        updated `(N, 1, H', W')` mask.
    """
    k_h, k_w = weight.shape[2], weight.shape[3]
    ones = torch.ones(1, 1, k_h, k_w, dtype=mask.dtype, device=mask.device)
    with torch.no_grad():
        coverage = F.conv2d(mask, ones, stride=stride, padding=padding)  # (N, 1, H', W')
        new_mask = (coverage > 0).to(mask.dtype)
        scale = (k_h * k_w) / coverage.clamp(min=1.0) * new_mask
    out = F.conv2d(x * mask, weight, stride=stride, padding=padding)
    return out * scale, new_mask


class PartialConv2d(nn.Module):
    """`partial_conv2d` with a learned, Xavier-initialised weight."""

    def __init__(self, c_in: int, c_out: int, kernel: int, stride: int = 1) -> None:
        super().__init__()
        self.stride = stride
        self.padding = kernel // 2
        self.weight = nn.Parameter(torch.empty(c_out, c_in, kernel, kernel))
        nn.init.xavier_normal_(self.weight)

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        return partial_conv2d(x, mask, self.weight, self.stride, self.padding)


class PartialBlock(nn.Module):
    """Partial convolution followed by ELU (or nothing, for the output layer)."""

    def __init__(
        self, c_in: int, c_out: int, kernel: int = 3, stride: int = 1, act: bool = True
    ) -> None:
        super().__init__()
        self.conv = PartialConv2d(c_in, c_out, kernel, stride)
        self.act = nn.ELU() if act else nn.Identity()

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        out, mask = self.conv(x, mask)
        return self.act(out), mask


class PartialResidual(nn.Module):
    """Pre-activated residual block: x + conv(ELU(conv(ELU(x))))."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = PartialConv2d(channels, channels, 3)
        self.conv2 = PartialConv2d(channels, channels, 3)

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        out, m = self.conv1(F.elu(x), mask)
        out, m = self.conv2(F.elu(out), m)
        return x + out, m


class Fuse(nn.Module):
    """Concatenated decoder + skip features -> 1x1 conv -> ELU. (No batch norm: training
    batches are two or four images, too few for its statistics.)"""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 1, bias=False)
        nn.init.xavier_normal_(self.conv.weight)

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        return F.elu(self.conv(torch.cat((x, skip), 1)))


def _up(x: Tensor) -> Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="nearest")


# bilinear doubling as a transposed convolution: each output pixel 3/4 of its nearer and 1/4
# of its farther input pixel in each direction
_BILINEAR_TAPS = (0.25, 0.75, 0.75, 0.25)


def _up_bilinear(x: Tensor) -> Tensor:
    """`(N, 1, H, W)` -> `(N, 1, 2H, 2W)`: what `F.interpolate(..., mode="bilinear",
    align_corners=False)` computes (the border pixels repeated outward), as a transposed
    convolution, which OpenVINO runs in half the time of its resize."""
    taps = torch.tensor(_BILINEAR_TAPS, dtype=x.dtype, device=x.device)
    kernel = (taps[:, None] * taps[None, :]).reshape(1, 1, 4, 4)
    return F.conv_transpose2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), kernel, stride=2, padding=3)


class PartialUNet(nn.Module):
    """The denoiser: `(x, mask)`, x `(N, c_in, H, W)` (depth in the paper), mask
    `(N, 1, H, W)` -> `(N, c_out, H, W)`, H and W multiples of 8. Width `ndf` (8 in the
    paper)."""

    def __init__(self, ndf: int = 8, c_in: int = 1, c_out: int = 1) -> None:
        super().__init__()
        self.ndf = ndf
        c1, c2, c4, c8 = ndf, 2 * ndf, 4 * ndf, 8 * ndf
        # encoder: 9 partial convolutions, each followed by ELU
        self.enc1_1 = PartialBlock(c_in, c1, 7)
        self.enc1_2 = PartialBlock(c1, c2, 5)
        self.enc2_1 = PartialBlock(c2, c4, 3, stride=2)
        self.enc2_2 = PartialBlock(c4, c4)
        self.enc2_3 = PartialBlock(c4, c4)
        self.enc3_1 = PartialBlock(c4, c8, 3, stride=2)
        self.enc3_2 = PartialBlock(c8, c8)
        self.enc3_3 = PartialBlock(c8, c8)
        self.enc4 = PartialBlock(c8, c8, 3, stride=2)
        # latent: two pre-activated residual blocks
        self.res1 = PartialResidual(c8)
        self.res2 = PartialResidual(c8)
        # decoder: 9 partial convolutions; up-sampling, skip fusion by 1x1 convolution
        self.dec4 = PartialBlock(c8, c8)
        self.fuse3 = Fuse(2 * c8, c8)
        self.dec3_3 = PartialBlock(c8, c8)
        self.dec3_2 = PartialBlock(c8, c8)
        self.dec3_1 = PartialBlock(c8, c4)
        self.fuse2 = Fuse(2 * c4, c4)
        self.dec2_3 = PartialBlock(c4, c4)
        self.dec2_2 = PartialBlock(c4, c4)
        self.dec2_1 = PartialBlock(c4, c2)
        self.fuse1 = Fuse(2 * c2, c2)
        self.dec1_2 = PartialBlock(c2, c1)
        self.dec1_1 = PartialBlock(c1, c_out, act=False)

    def forward(self, depth: Tensor, mask: Tensor) -> Tensor:
        out, m = self.enc1_1(depth, mask)
        skip1, m = self.enc1_2(out, m)  # (N, 2ndf, H, W)
        out, m = self.enc2_1(skip1, m)
        out, m = self.enc2_2(out, m)
        skip2, m = self.enc2_3(out, m)  # (N, 4ndf, H/2, W/2)
        out, m = self.enc3_1(skip2, m)
        out, m = self.enc3_2(out, m)
        skip3, m = self.enc3_3(out, m)  # (N, 8ndf, H/4, W/4)
        out, m = self.enc4(skip3, m)  # (N, 8ndf, H/8, W/8)
        out, m = self.res1(out, m)
        out, m = self.res2(out, m)

        out, m = self.dec4(_up(out), _up(m))  # (N, 8ndf, H/4, W/4)
        out = self.fuse3(out, skip3)
        out, m = self.dec3_3(out, m)
        out, m = self.dec3_2(out, m)
        out, m = self.dec3_1(_up(out), _up(m))  # (N, 4ndf, H/2, W/2)
        out = self.fuse2(out, skip2)
        out, m = self.dec2_3(out, m)
        out, m = self.dec2_2(out, m)
        out, m = self.dec2_1(_up(out), _up(m))  # (N, 2ndf, H, W)
        out = self.fuse1(out, skip1)
        out, m = self.dec1_2(out, m)
        out, _ = self.dec1_1(out, m)  # (N, 1, H, W)
        return out


class QuarterUNet(nn.Module):
    """The fast form's network: `(N, c_in, H, W)` features at a quarter of the frame's
    resolution -> `(N, c_out, H, W)`, H and W multiples of 4; width `ndf`. Plain 3x3
    convolutions with ELU at 1/4, 1/8 and 1/16 of the resolution, skips at 1/4 and 1/8.
    Not partial convolutions: their mask arithmetic costs as much as the convolutions at
    these widths, and each input cell already carries its share of valid pixels."""

    def __init__(self, ndf: int = 8, c_in: int = FAST_FEATURES, c_out: int = FAST_OUTPUTS) -> None:
        super().__init__()
        self.ndf = ndf
        c1, c2 = ndf, 2 * ndf
        self.enc1_1 = nn.Conv2d(c_in, c1, 3, padding=1)
        self.enc1_2 = nn.Conv2d(c1, c1, 3, padding=1)
        self.enc2_1 = nn.Conv2d(c1, c2, 3, stride=2, padding=1)
        self.enc2_2 = nn.Conv2d(c2, c2, 3, padding=1)
        self.enc3_1 = nn.Conv2d(c2, c2, 3, stride=2, padding=1)
        self.enc3_2 = nn.Conv2d(c2, c2, 3, padding=1)
        self.dec2 = nn.Conv2d(2 * c2, c2, 3, padding=1)
        self.dec1 = nn.Conv2d(c2 + c1, c1, 3, padding=1)
        self.out = nn.Conv2d(c1, c_out, 1)
        nn.init.zeros_(self.out.weight)
        if self.out.bias is not None:  # it has one (the default)
            nn.init.zeros_(self.out.bias)

    def forward(self, x: Tensor) -> Tensor:
        skip1 = F.elu(self.enc1_2(F.elu(self.enc1_1(x))))  # (N, ndf, H, W)
        skip2 = F.elu(self.enc2_2(F.elu(self.enc2_1(skip1))))  # (N, 2ndf, H/2, W/2)
        out = F.elu(self.enc3_2(F.elu(self.enc3_1(skip2))))  # (N, 2ndf, H/4, W/4)
        out = F.elu(self.dec2(torch.cat((_up(out), skip2), 1)))
        out = F.elu(self.dec1(torch.cat((_up(out), skip1), 1)))
        return self.out(out)


def neighbours(x: Tensor, radius: int = FILTER_RADIUS) -> Tensor:
    """The values of each pixel's (2r+1)^2 window, zero beyond the border: `(N, 1, H, W)` ->
    `(N, (2r+1)^2, H, W)`, window row-major (the centre is channel (2r+1)^2 // 2). A
    convolution with one-hot kernels: one fast operator in the exported graph."""
    k = 2 * radius + 1
    eye = torch.eye(k * k, dtype=x.dtype, device=x.device).reshape(k * k, 1, k, k)
    return F.conv2d(x, eye, padding=radius)


def window3(x: Tensor) -> list[Tensor]:
    """The 9 values of each pixel's 3x3 window as 9 tensors of `x`'s shape `(N, C, H, W)`,
    zero beyond the border, row-major (the centre is item 4): `neighbours(x, 1)` as slices
    of one padded copy, which the engines run several times faster than the one-hot
    convolution and a sort over its channels."""
    return window(x, 1)


def window(x: Tensor, radius: int) -> list[Tensor]:
    """`window3` for a (2r+1)^2 window: its values as (2r+1)^2 tensors of `x`'s shape, zero
    beyond the border, row-major (the centre is item (2r+1)^2 // 2)."""
    r = radius
    padded = F.pad(x, (r, r, r, r))
    steps = range(-r, r + 1)
    return [_shifted(padded, dy, dx, r) for dy in steps for dx in steps]


def _shifted(padded: Tensor, dy: int, dx: int, pad: int = 1) -> Tensor:
    """From a copy padded by `pad` pixels on every side, each pixel's neighbour at (dy, dx)."""
    h, w = padded.shape[-2] - 2 * pad, padded.shape[-1] - 2 * pad
    return padded[..., pad + dy : pad + dy + h, pad + dx : pad + dx + w]


def _sorting_network(n: int) -> list[tuple[int, int]]:
    """Compare-exchange pairs that sort n values: Batcher's odd-even merge sort for the next
    power of two, without the pairs past n (those would compare with +inf padding)."""
    size = 1 << max(n - 1, 0).bit_length()
    pairs, p = [], 1
    while p < size:
        k = p
        while k >= 1:
            for j in range(k % p, size - k, 2 * k):
                for i in range(min(k, size - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return [(a, b) for a, b in pairs if b < n]


SORT9 = _sorting_network(9)  # 28 pairs
# half of a pixel's 8 neighbours (right, below-left, below, below-right); the others are
# their opposites, and the smoother's weights are symmetric, so each pair is computed once
_HALF_OFFSETS = ((0, 1), (1, -1), (1, 0), (1, 1))


def edge_aware_mean(
    depth: Tensor,
    mask: Tensor,
    radius: int = FILTER_RADIUS,
    relative_range: float = FILTER_RANGE,
    passes: int = FILTER_PASSES,
) -> Tensor:
    """A weighted mean over each valid pixel's window of valid pixels, weight
    exp(-((d_j - d_i) / (relative_range · d_i))^2), applied `passes` times: smooths a surface
    and leaves its edges alone. `(N, 1, H, W)` metres -> `(N, 1, H, W)`, zero where `mask` is."""
    m_n = neighbours(mask, radius)  # (N, K, H, W)
    for _ in range(passes):
        d_n = neighbours(depth, radius)  # (N, K, H, W)
        scale = relative_range * depth + 1e-6
        weight = m_n * torch.exp(-torch.square((d_n - depth) / scale))
        total = weight.sum(1, keepdim=True)
        depth = (weight * d_n).sum(1, keepdim=True) / total.clamp(min=1e-6) * mask
    return depth


def masked_median3(depth: Tensor, mask: Tensor) -> Tensor:
    """The median of each valid pixel's valid 3x3 neighbours (the mean of the middle two
    of an even count): `(N, 1, H, W)` -> `(N, 1, H, W)`, zero where `mask` is. A flying
    pixel has its surfaces on either side and lands on one of them. Sorted by a sorting
    network (`SORT9`) of elementwise min and max, the invalid ones last."""
    middle, _ = _median_of_valid(window3(depth), window3(mask), SORT9)
    return middle * mask


def _median_of_valid(
    values: list[Tensor], valid: list[Tensor], pairs: list[tuple[int, int]]
) -> tuple[Tensor, Tensor]:
    """Per pixel, the median of those of `values` whose `valid` is 1 (the mean of the middle
    two of an even count; 0 where none is), and their count: sorted by the sorting network
    `pairs` of elementwise min and max, the invalid ones last. All `(N, 1, H, W)`."""
    invalid = torch.full_like(values[0], 1e4)
    v = [torch.where(m > 0, d, invalid) for d, m in zip(values, valid, strict=True)]
    for i, j in pairs:
        v[i], v[j] = torch.minimum(v[i], v[j]), torch.maximum(v[i], v[j])
    count = torch.stack(valid).sum(0)
    low = torch.div(count - 1, 2, rounding_mode="floor")
    high = torch.div(count, 2, rounding_mode="floor")
    middle = torch.zeros_like(values[0])
    for k, value in enumerate(v):
        middle = middle + value * ((low == k).to(value.dtype) + (high == k).to(value.dtype))
    return 0.5 * middle * (count > 0).to(count.dtype), count


def erosions(mask: Tensor, levels: int = CHAIN_RIM_LEVELS) -> Tensor:
    """`(N, 1, H, W)` -> `(N, levels, H, W)`: channel k is 1 where every pixel within k + 1
    (Chebyshev) is valid, a distance-to-invalid code; the image border is not invalid."""
    out, m = [], mask
    for _ in range(levels):
        m = -F.max_pool2d(-m, 3, stride=1, padding=1)
        out.append(m)
    return torch.cat(out, 1)


def disparity_smooth(
    depth: Tensor, mask: Tensor, fb: Tensor, passes: int = CHAIN_PASSES,
    sigma_px: float = CHAIN_SIGMA_PX,
) -> Tensor:  # fmt: skip
    """`passes` edge-stopping weighted means over each valid pixel's valid 3x3 neighbours,
    in the disparity domain, where a stereo camera's error is the same everywhere:
    weight exp(-((disp_j - disp_i) / sigma_px)^2), disp = fb / depth. Only adjacent pixels
    are averaged, so nothing crosses an invalid gap, however thin. `depth`, `mask`
    `(N, 1, H, W)` metres; `fb` `(N, 1, 1, 1)` or a scalar tensor, f (px) x baseline (m)."""
    disp = fb / depth.clamp(min=0.05) * mask  # (N, 1, H, W) pixels
    disp = smooth_disparity(disp, mask, passes, sigma_px)
    return fb / disp.clamp(min=1e-6) * mask


def smooth_disparity(
    disp: Tensor, mask: Tensor, passes: int = CHAIN_PASSES, sigma_px: float = CHAIN_SIGMA_PX
) -> Tensor:
    """`disparity_smooth` on disparity itself: `(N, 1, H, W)` pixels -> the same."""
    mask_p = F.pad(mask, (1, 1, 1, 1))
    both_valid = [mask * _shifted(mask_p, dy, dx) for dy, dx in _HALF_OFFSETS]
    inv_sigma = 1.0 / sigma_px
    for _ in range(passes):
        disp_p = F.pad(disp, (1, 1, 1, 1))
        total, weighted = mask, disp  # the pixel itself, weight 1
        for (dy, dx), valid in zip(_HALF_OFFSETS, both_valid, strict=True):
            other = _shifted(disp_p, dy, dx)
            weight = valid * torch.exp(-torch.square((other - disp) * inv_sigma))
            back = _shifted(F.pad(weight, (1, 1, 1, 1)), -dy, -dx)  # the pair seen from p - o
            total = total + weight + back
            weighted = weighted + weight * other + back * _shifted(disp_p, -dy, -dx)
        disp = weighted / total.clamp(min=1e-6) * mask
    return disp


def _fb(depth: Tensor, full_width: int | None = None) -> Tensor:
    """f · baseline of a D415 at the width of `depth` `(N, 1, H, W)`, or at `full_width`
    for a crop of a wider frame: `(N, 1, 1, 1)`; a tensor of the input's width, so that an
    exported graph keeps W dynamic."""
    if full_width is not None:
        return torch.full_like(depth[:, :, :1, :1], full_width * D415_FB_PER_WIDTH)
    return torch.ones_like(depth[:, :, :1, :]).sum(-1, keepdim=True) * D415_FB_PER_WIDTH


def classical_chain(depth: Tensor, mask: Tensor) -> Tensor:
    """The chain form's base: `disparity_smooth` with a D415's f · baseline for the
    image's width. `(N, 1, H, W)` metres -> `(N, 1, H, W)`, zero where `mask` is."""
    return disparity_smooth(depth, mask, _fb(depth))


def edge_guard(out: Tensor, base: Tensor, depth: Tensor, mask: Tensor) -> Tensor:
    """`out` held within `GUARD_AGREE` of `base` (relative to the input depth) at the pixels
    where the input's valid 3x3 range exceeds `GUARD_EDGE_SPAN` of the depth (an edge) and at
    least one valid neighbour lies within `GUARD_AGREE` of the pixel (a surface, not a
    flying pixel); `out` elsewhere. All `(N, 1, H, W)` metres, zero where `mask` is."""
    d_n, m_n = window3(depth), window3(mask)
    tol = GUARD_AGREE * depth
    invalid = torch.full_like(depth, 1e4)
    agree, far, near = torch.zeros_like(depth), depth * mask, torch.where(mask > 0, depth, invalid)
    for k, (d, m) in enumerate(zip(d_n, m_n, strict=True)):
        if k == 4:
            continue
        agree = agree + m * ((d - depth).abs() < tol).to(depth.dtype)
        far = torch.maximum(far, d * m)
        near = torch.minimum(near, torch.where(m > 0, d, invalid))
    held = (far - near > GUARD_EDGE_SPAN * depth) & (agree > 0.5) & (mask > 0)
    clamped = torch.minimum(torch.maximum(out, base - tol), base + tol)
    return torch.where(held, clamped, out) * mask


SORT4 = _sorting_network(4)  # 5 pairs
# the fast form's upsampling: for each pixel of a 2x2 block (`pixel_unshuffle`'s order: top
# left, top right, bottom left, bottom right), the half-resolution estimates it mixes: its own
# block's, and the blocks beside, above or below and diagonally towards its corner
_CANDIDATES = tuple(
    offset
    for a, b in ((0, 0), (0, 1), (1, 0), (1, 1))
    for offset in ((0, 0), (2 * a - 1, 0), (0, 2 * b - 1), (2 * a - 1, 2 * b - 1))
)


def _block_median(values: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """The median of each 2x2 block's valid pixels (the mean of the middle two of an even
    count), from `(N, 4, H, W)` values and validity (`pixel_unshuffle`d): `(N, 1, H, W)`
    median, 0 where none is valid, and the valid count. Unlike the mean, a block of three
    pixels on a surface and one flying pixel gives the surface."""
    return _median_of_valid(
        [values[:, k : k + 1] for k in range(4)], [valid[:, k : k + 1] for k in range(4)], SORT4
    )


def _softmax_mix(scores: Tensor, values: Tensor) -> Tensor:
    """`(softmax(scores, dim=2) * values).sum(2)` for 4 candidates on dim 2, written out over
    them: the engines fuse these element-wise operators into one pass, where a softmax and a
    sum over a middle axis take three (and most of the upsampling's time)."""
    s = [scores[:, :, k] for k in range(4)]
    v = [values[:, :, k] for k in range(4)]
    top = torch.maximum(torch.maximum(s[0], s[1]), torch.maximum(s[2], s[3]))
    e = [torch.exp(sk - top) for sk in s]
    return (e[0] * v[0] + e[1] * v[1] + e[2] * v[2] + e[3] * v[3]) / (e[0] + e[1] + e[2] + e[3])


def _quarter_features(disp2: Tensor, base2: Tensor, mask2: Tensor, count: Tensor) -> Tensor:
    """The fast form's network input from half-resolution disparity `disp2`, its smoothed
    `base2`, validity `mask2` and valid pixels per block `count` (0-4), all `(N, 1, H, W)`:
    `(N, FAST_FEATURES, H/2, W/2)`: the mean smoothed disparity (scaled to about 1), the mean
    absolute residual to it (the noise), the valid pixels per cell / 16 (0-0.25, the scale it
    was trained with), the disparity range (an edge), the share of valid blocks, and each of
    the cell's four half-resolution pixels' smoothed disparity and residual against that
    mean (the detail the mean hides)."""
    valid2 = F.avg_pool2d(mask2, 2)
    norm = valid2.clamp(min=0.25)
    mean = F.avg_pool2d(base2 * mask2, 2) / norm
    noise = F.avg_pool2d((disp2 - base2).abs() * mask2, 2) / norm
    high = F.max_pool2d(base2 * mask2, 2)
    low = -F.max_pool2d(-(base2 * mask2 + (1.0 - mask2) * 1e3), 2)
    span = (high - low).clamp(min=0.0, max=50.0) * (valid2 > 0).to(disp2.dtype)
    share = F.avg_pool2d(count, 2) * 0.0625
    shape = F.pixel_unshuffle((base2 - _up(mean)) * mask2, 2).clamp(min=-5.0, max=5.0)
    residual = F.pixel_unshuffle((disp2 - base2) * mask2, 2).clamp(min=-5.0, max=5.0)
    return torch.cat((mean * 0.05, noise, share, span * 0.1, valid2, shape, residual), 1)


def _mean_depth(depth: Tensor, mask: Tensor) -> Tensor:
    """Each image's mean valid depth `(N, 1, 1, 1)`, 1 m for an empty image."""
    count = mask.sum((2, 3), keepdim=True)
    total = (depth * mask).sum((2, 3), keepdim=True)
    return torch.where(count > 0, total / count.clamp(min=1.0), torch.ones_like(total))


class DenoiserNet(nn.Module):
    """`PartialUNet` in one of `FORMS` (see the module docstring), for any H and W: pads with
    invalid (zero) pixels to a multiple of 8 and crops back. This is the module exported to
    ONNX (inputs `depth`, `mask`; output `denoised`, all `(N, 1, H, W)` float32 metres)."""

    def __init__(self, ndf: int = 8, form: str = "direct") -> None:
        super().__init__()
        if form not in FORMS:
            raise ValueError(f"unknown network form {form!r} (known: {', '.join(FORMS)})")
        self.form = form
        self.multiple = FAST_MULTIPLE if form == "fast" else MULTIPLE
        self.net: PartialUNet | QuarterUNet
        if form == "fast":
            self.net = QuarterUNet(ndf)  # its output layer starts at zero
            return
        k = (2 * FILTER_RADIUS + 1) ** 2
        c_in, c_out = {
            "direct": (1, 1), "residual": (1, 1), "filtered": (2, k),
            "chain": (3 + CHAIN_RIM_LEVELS, 11), "guarded": (3 + CHAIN_RIM_LEVELS, 11),
        }[form]  # fmt: skip
        self.net = PartialUNet(ndf, c_in, c_out)
        if form != "direct":  # start as the identity (residual) or the filter (filtered)
            nn.init.zeros_(self.net.dec1_1.conv.weight)

    def forward(self, depth: Tensor, mask: Tensor, full_width: int | None = None) -> Tensor:
        """`full_width`: the width of the frame `depth` was cropped from (training crops);
        none for a whole frame, as in the exported graph."""
        h, w = depth.shape[-2], depth.shape[-1]
        pad_h = (self.multiple - h % self.multiple) % self.multiple
        pad_w = (self.multiple - w % self.multiple) % self.multiple
        depth_p = F.pad(depth, (0, pad_w, 0, pad_h))
        mask_p = F.pad(mask, (0, pad_w, 0, pad_h))
        if self.form == "direct":
            out = self.net(depth_p, mask_p)
        elif self.form == "residual":
            s = _mean_depth(depth_p, mask_p)  # (N, 1, 1, 1)
            correction = self.net(depth_p / s * mask_p, mask_p)
            out = depth_p + mask_p * s * RESIDUAL_SCALE * correction
        elif self.form == "filtered":
            out = self._filtered(depth_p, mask_p)
        elif self.form == "fast":  # f · b of the unpadded width, as below
            out = self._fast(depth_p, mask_p, _fb(depth, full_width))
        else:  # the unpadded width's f · b
            fb = _fb(depth, full_width)
            out = self._chain(depth_p, mask_p, fb, guard=self.form == "guarded")
        return out[..., :h, :w]

    def _chain(self, depth: Tensor, mask: Tensor, fb: Tensor, guard: bool) -> Tensor:
        fp32 = torch.autocast(device_type=depth.device.type, enabled=False)
        with fp32:  # the chain and the final sum in float32, as in `_filtered`
            depth, mask = depth.float(), mask.float()
            base = disparity_smooth(depth, mask, fb)  # (N, 1, H, W)
            median = masked_median3(depth, mask)
            s = _mean_depth(depth, mask)
            scale = RESIDUAL_SCALE * s
            x = torch.cat((
                (base / s - 1.0) * mask, (depth - base) / scale, (median - base) / scale,
                erosions(mask),
            ), 1)  # fmt: skip
        out = self.net(x, mask)  # (N, 11, H, W): 8 gates, 2 blends, a residual
        with fp32:
            out = out.float()
            b_n, m_n = window3(base), window3(mask)
            moved = torch.zeros_like(base)  # the gates, one per neighbour but the centre
            for gate, k in enumerate((0, 1, 2, 3, 5, 6, 7, 8)):
                moved = moved + out[:, gate : gate + 1] * (b_n[k] - base) * m_n[k]
            blends = out[:, 8:9] * (depth - base) + out[:, 9:10] * (median - base)
            residual = out[:, 10:11] * scale
            denoised = (base + moved + blends + residual) * mask
            return edge_guard(denoised, base, depth, mask) if guard else denoised

    def _fast(self, depth: Tensor, mask: Tensor, fb: Tensor) -> Tensor:
        fp32 = torch.autocast(device_type=depth.device.type, enabled=False)
        with fp32:
            depth, mask = depth.float(), mask.float()
            disp = fb / depth.clamp(min=0.05) * mask  # (N, 1, H, W) pixels
            block_disp = F.pixel_unshuffle(disp, 2)  # (N, 4, H/2, W/2): each 2x2 block
            disp2, count = _block_median(block_disp, F.pixel_unshuffle(mask, 2))
            mask2 = (count > 0).to(disp.dtype)
            base2 = smooth_disparity(disp2, mask2, FAST_PASSES)  # (N, 1, H/2, W/2)
            x = _quarter_features(disp2, base2, mask2, count)
        out = self.net(x)  # (N, FAST_OUTPUTS, H/4, W/4)
        with fp32:
            out = out.float()
            residual = _up_bilinear(out[:, :1])
            estimate = (base2 + residual) * mask2  # (N, 1, H/2, W/2) pixels
            # the logits, range and keep need no interpolation; split and mapped at a quarter
            # of the resolution, where that costs a quarter
            logits = _up(out[:, 1:5])
            # the range within e^±8 of its start: beyond, exp would overflow to inf and 0 · inf
            # give NaN where a pixel equals a candidate
            inv_range = _up(torch.exp(-out[:, 5:6].clamp(min=-8.0, max=8.0)) / CHAIN_SIGMA_PX)
            keep = _up(torch.sigmoid(out[:, 6:7] + FAST_KEEP_BIAS))
            est_p = F.pad(estimate, (1, 1, 1, 1))
            # (N, corner, candidate, H/2, W/2): all 16 at once, a few large operators
            values = torch.cat([_shifted(est_p, dy, dx) for dy, dx in _CANDIDATES], 1).unflatten(1, (4, 4))  # fmt: skip
            own = block_disp.unsqueeze(2)  # (N, 4, 1, H/2, W/2): each corner's measurement
            closeness = torch.square((own - values) * inv_range.unsqueeze(1))
            # a block without a positive disparity (none of its pixels valid, or a correction
            # that overshot) never takes part: a fixed penalty would not do, as a far valid
            # candidate's closeness can exceed it
            scores = torch.where(values > 0, logits.unsqueeze(1) - closeness, -1e9)
            mixed = _softmax_mix(scores, values)  # (N, 4, H/2, W/2)
            corners = mixed + keep * (block_disp - mixed)
            disp_out = F.pixel_shuffle(corners, 2)  # (N, 1, H, W)
            return fb / disp_out.clamp(min=1e-3) * mask

    def _filtered(self, depth: Tensor, mask: Tensor) -> Tensor:
        # the filter and the final sum stay in float32 under bf16 autocast: bfloat16 keeps
        # about 1 cm of a 3 m depth, only the network's correction may be that coarse
        fp32 = torch.autocast(device_type=depth.device.type, enabled=False)
        with fp32:
            depth, mask = depth.float(), mask.float()
            base = edge_aware_mean(depth, mask)  # (N, 1, H, W)
            s = _mean_depth(depth, mask)
            x = torch.cat(((base / s - 1.0) * mask, (depth - base) / (RESIDUAL_SCALE * s)), 1)
        out = self.net(x, mask)  # (N, K, H, W): K - 1 gates and the residual at the centre
        with fp32:
            out = out.float()
            centre = out.shape[1] // 2
            b_n, m_n = neighbours(base), neighbours(mask)  # (N, K, H, W)
            # the centre's "difference to itself" is zero: its channel carries the residual
            diffs = (b_n - base) * m_n
            gates = torch.cat((out[:, :centre], out[:, centre + 1 :]), 1)
            diffs = torch.cat((diffs[:, :centre], diffs[:, centre + 1 :]), 1)
            moved = (gates * diffs).sum(1, keepdim=True)
            residual = out[:, centre : centre + 1] * RESIDUAL_SCALE * s
            return (base + moved + residual) * mask


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_macs(model: PartialUNet | DenoiserNet, height: int, width: int) -> int:
    """Multiply-accumulates of the learned convolutions for one `(1, 1, H, W)` input: of a
    U-Net given that input, or of a whole `DenoiserNet` given an `(H, W)` frame."""
    macs = 0

    def hook(module: nn.Module, inputs: tuple[Tensor, ...], output: object) -> None:
        nonlocal macs
        out = output[0] if isinstance(output, tuple) else output
        weight = module.weight
        if not isinstance(out, Tensor) or not isinstance(weight, Tensor):
            raise TypeError(f"unexpected module output or weight in {type(module).__name__}")
        macs += out.shape[0] * out.shape[-2] * out.shape[-1] * weight.numel()

    net = model.net if isinstance(model, DenoiserNet) else model
    handles = [
        m.register_forward_hook(hook)
        for m in net.modules()
        if isinstance(m, PartialConv2d | nn.Conv2d)
    ]
    try:
        with torch.no_grad():
            model.eval()
            if isinstance(model, DenoiserNet):
                model(torch.full((1, 1, height, width), 2.0), torch.ones(1, 1, height, width))
            else:
                c_in = model.enc1_1.conv.weight.shape[1]
                model(torch.ones(1, c_in, height, width), torch.ones(1, 1, height, width))
    finally:
        for h in handles:
            h.remove()
    return macs
