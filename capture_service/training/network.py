"""The partial-convolution U-Net of Sterzentsenko et al., "Self-Supervised Deep Depth
Denoising" (ICCV 2019), with partial convolutions after Liu et al. (ECCV 2018).

Every convolution sees only valid pixels: it convolves x·m, rescales by window / sum(m) where
sum(m) > 0, outputs zero elsewhere and passes on the mask (sum(m) > 0). The mask starts as
"depth > 0" and is carried layer by layer as an explicit argument: the modules hold no state
between calls, so one model exports to ONNX and serves several threads.

Shapes: depth and mask are `(N, 1, H, W)` with H and W multiples of 8 (`DenoiserNet` pads and
crops other sizes).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

MULTIPLE = 8  # three stride-2 stages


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


class PartialUNet(nn.Module):
    """The denoiser: `(depth, mask)` `(N, 1, H, W)` -> denoised depth `(N, 1, H, W)`, H and W
    multiples of 8. Width `ndf` (8 in the paper)."""

    def __init__(self, ndf: int = 8) -> None:
        super().__init__()
        self.ndf = ndf
        c1, c2, c4, c8 = ndf, 2 * ndf, 4 * ndf, 8 * ndf
        # encoder: 9 partial convolutions, each followed by ELU
        self.enc1_1 = PartialBlock(1, c1, 7)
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
        self.dec1_1 = PartialBlock(c1, 1, act=False)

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


class DenoiserNet(nn.Module):
    """`PartialUNet` for any H and W: pads with invalid (zero) pixels to a multiple of 8 and
    crops back. This is the module exported to ONNX (inputs `depth`, `mask`; output
    `denoised`, all `(N, 1, H, W)` float32 metres)."""

    def __init__(self, ndf: int = 8) -> None:
        super().__init__()
        self.net = PartialUNet(ndf)

    def forward(self, depth: Tensor, mask: Tensor) -> Tensor:
        h, w = depth.shape[-2], depth.shape[-1]
        pad_h = (MULTIPLE - h % MULTIPLE) % MULTIPLE
        pad_w = (MULTIPLE - w % MULTIPLE) % MULTIPLE
        depth_p = F.pad(depth, (0, pad_w, 0, pad_h))
        mask_p = F.pad(mask, (0, pad_w, 0, pad_h))
        out = self.net(depth_p, mask_p)
        return out[..., :h, :w]


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_macs(model: PartialUNet, height: int, width: int) -> int:
    """Multiply-accumulates of the learned convolutions for one `(1, 1, H, W)` input."""
    macs = 0

    def hook(module: nn.Module, inputs: tuple[Tensor, ...], output: object) -> None:
        nonlocal macs
        out = output[0] if isinstance(output, tuple) else output
        weight = module.weight
        if not isinstance(out, Tensor) or not isinstance(weight, Tensor):
            raise TypeError(f"unexpected module output or weight in {type(module).__name__}")
        macs += out.shape[-2] * out.shape[-1] * weight.numel()

    handles = [
        m.register_forward_hook(hook)
        for m in model.modules()
        if isinstance(m, PartialConv2d | nn.Conv2d)
    ]
    try:
        with torch.no_grad():
            model.eval()
            model(torch.ones(1, 1, height, width), torch.ones(1, 1, height, width))
    finally:
        for h in handles:
            h.remove()
    return macs
