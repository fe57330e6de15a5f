"""The self-supervised losses: hand-computed values, masking, SSIM, BerHu, normals, and the
combined multi-view loss on a synthetic three-camera scene."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from test_splatting import _one_thread, intrinsics, look_pose, render_plane  # noqa: E402, F401

from capture_service.training.losses import (  # noqa: E402
    SSIM_C1,
    SelfSupervisedLoss,
    berhu,
    charbonnier,
    normal_loss,
    normal_smoothness_loss,
    normals_from_depth,
    photometric_loss,
    ssim,
    ssim_loss,
)

H, W = 24, 32


def _images(c: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x = torch.rand(2, c, H, W)
    y = (x + 0.2 * torch.randn_like(x)).clamp(0, 1)
    mask = (torch.rand(2, 1, H, W) > 0.3).float()
    return x, y, mask


def _hide(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """`x` with different values where `mask` is 0."""
    return torch.where(mask > 0, x, torch.rand_like(x) * 5 - 2)


# --- Charbonnier ---


def test_charbonnier_known_value_zero_and_mask():
    pred = torch.tensor([0.3, 0.0, 7.0]).reshape(1, 1, 1, 3)
    target = torch.zeros(1, 1, 1, 3)
    mask = torch.tensor([1.0, 1.0, 0.0]).reshape(1, 1, 1, 3)
    # (sqrt(0.3² + 0.4²) - 0.4 + 0) / 2 counted pixels
    assert charbonnier(pred, target, mask, eps=0.4).item() == pytest.approx(0.05, abs=1e-6)
    # the paper's eps² = 0.2
    expected = (math.sqrt(0.09 + 0.2) - math.sqrt(0.2)) / 2
    assert charbonnier(pred, target, mask).item() == pytest.approx(expected, abs=1e-6)
    # sqrt(eps²) - eps: zero up to float32 rounding of the square root
    assert charbonnier(target, target, torch.ones_like(mask)).item() == pytest.approx(0.0, abs=1e-6)
    x, y, m = _images(3)
    assert charbonnier(x, y, m) > 0
    assert charbonnier(_hide(x, m), y, m) == charbonnier(x, y, m)


# --- SSIM ---


def test_ssim_of_an_image_with_itself_is_one():
    x, _, _ = _images(3)
    assert ssim(x, x).shape == x.shape
    assert torch.allclose(ssim(x, x), torch.ones_like(x), atol=1e-5)
    flat = torch.full((1, 1, H, W), 0.4)
    assert torch.allclose(ssim(flat, flat), torch.ones_like(flat), atol=1e-5)


def test_ssim_of_constant_images_is_the_luminance_term():
    a, b = 0.2, 0.6
    s = ssim(torch.full((1, 1, H, W), a), torch.full((1, 1, H, W), b))
    # no variance: SSIM = (2ab + C1) / (a² + b² + C1) everywhere
    expected = (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)
    assert torch.allclose(s, torch.full_like(s, expected), atol=1e-5)


def test_ssim_loss_zero_positive_and_mask():
    x, y, mask = _images()
    assert ssim_loss(x, x, mask).item() == pytest.approx(0.0, abs=1e-6)
    assert ssim_loss(x, y, mask) > 0.01
    assert ssim(x, y).mean() < 0.99
    # hidden values may sit inside a counted pixel's window: zeroed before filtering
    assert ssim_loss(_hide(x, mask), _hide(y, mask), mask).item() == pytest.approx(
        ssim_loss(x, y, mask).item(), abs=1e-7
    )


def test_photometric_loss_is_the_papers_mix():
    x, y, mask = _images()
    assert photometric_loss(x, x, mask).item() == pytest.approx(0.0, abs=1e-6)
    expected = 0.15 * charbonnier(x, y, mask) + 0.85 * ssim_loss(x, y, mask)
    assert photometric_loss(x, y, mask).item() == pytest.approx(expected.item(), rel=1e-6)
    hidden = photometric_loss(_hide(x, mask), y, mask)
    assert hidden.item() == pytest.approx(photometric_loss(x, y, mask).item(), abs=1e-7)


# --- BerHu ---


def test_berhu_both_branches_with_given_c():
    pred = torch.tensor([0.1, -1.0]).reshape(1, 1, 1, 2)
    target = torch.zeros_like(pred)
    mask = torch.ones_like(pred)
    # |0.1| <= 0.5: L1 -> 0.1; |1.0| > 0.5: (1 + 0.25) / (2 * 0.5) = 1.25
    assert berhu(pred, target, mask, c=0.5).item() == pytest.approx(0.675, abs=1e-6)
    # continuous at c
    at_c = torch.full((1, 1, 1, 1), 0.5)
    assert berhu(at_c, torch.zeros_like(at_c), torch.ones_like(at_c), c=0.5).item() == 0.5


def test_berhu_default_c_is_a_fifth_of_the_largest_counted_residual():
    pred = torch.tensor([0.1, 0.5, -1.0, 50.0]).reshape(1, 1, 2, 2)
    target = torch.zeros_like(pred)
    mask = torch.tensor([1.0, 1.0, 1.0, 0.0]).reshape(1, 1, 2, 2)
    # c = 0.2 * 1.0 (the 50 is masked out): 0.1 -> 0.1, 0.5 -> 0.29 / 0.4, 1.0 -> 1.04 / 0.4
    expected = (0.1 + 0.725 + 2.6) / 3
    assert berhu(pred, target, mask).item() == pytest.approx(expected, abs=1e-5)
    assert berhu(pred, target, mask).item() == pytest.approx(
        berhu(_hide(pred, mask), target, mask).item(), abs=1e-6
    )
    assert berhu(target, target, mask).item() == 0.0
    pred.requires_grad_()
    berhu(pred, target, mask).backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()
    assert pred.grad[0, 0, 1, 1] == 0  # the masked pixel


# --- normals ---


def _plane(normal: tuple[float, float, float], distance: float = 2.0):
    """Depth `(1, 1, H, W)` of a plane with unit `normal` (camera frame) through (0, 0,
    distance), and `K` `(1, 3, 3)`."""
    K = intrinsics(H, W, 30.0)
    depth, _ = render_plane(K, torch.eye(4, dtype=torch.float64), (H, W), (0, 0, distance), normal)
    return depth, K.float()[None]


def test_normals_of_a_plane_are_the_planes_normal():
    n = torch.tensor([0.3, -0.2, -1.0])
    n = n / n.norm()
    depth, K = _plane(tuple(n.tolist()))
    normals, valid = normals_from_depth(depth, K)
    assert normals.shape == (1, 3, H, W) and valid.shape == (1, 1, H, W)
    assert (valid[..., :-1, :-1] == 1).all()
    assert (valid[..., -1, :] == 0).all() and (valid[..., :, -1] == 0).all()
    inside = valid[0, 0] > 0
    # oriented towards the camera, as the plane's given normal is
    assert torch.allclose(normals[0][:, inside].T, n.expand(int(inside.sum()), 3), atol=1e-3)

    # a hole invalidates the normals that need it: its own, its left and upper neighbours'
    holed = depth.clone()
    holed[0, 0, 10, 10] = 0
    _, valid = normals_from_depth(holed, K)
    assert valid[0, 0, 10, 10] == 0 and valid[0, 0, 10, 9] == 0 and valid[0, 0, 9, 10] == 0
    assert valid[0, 0, 10, 11] == 1 and valid[0, 0, 11, 10] == 1


def test_normal_loss_zero_for_identical_and_one_minus_cos_for_tilted():
    front, K = _plane((0.0, 0.0, -1.0))
    mask = torch.ones_like(front)
    assert normal_loss(front, front, K, mask).item() == pytest.approx(0.0, abs=1e-6)
    angle = math.radians(20)
    tilted, _ = _plane((math.sin(angle), 0.0, -math.cos(angle)))
    loss = normal_loss(tilted, front, K, mask)
    assert loss.item() == pytest.approx(1 - math.cos(angle), abs=1e-3)
    # masked pixels do not count
    half = mask.clone()
    half[..., :, W // 2 :] = 0
    mixed = torch.where(half > 0, tilted, front)
    assert normal_loss(mixed, tilted, K, half).item() == pytest.approx(0.0, abs=1e-5)


def test_normal_smoothness_zero_for_a_plane_positive_for_noise():
    depth, K = _plane((0.3, -0.2, -0.93))
    mask = torch.ones_like(depth)
    assert normal_smoothness_loss(depth, K, mask).item() == pytest.approx(0.0, abs=1e-4)
    noisy = depth + 0.01 * torch.randn_like(depth)
    assert normal_smoothness_loss(noisy, K, mask) > 0.05
    # noise only under the mask is ignored (the kept pixels' normals and neighbours are clean)
    keep = torch.zeros_like(mask)
    keep[..., : H // 2, :] = 1
    bottom_noise = torch.where(keep > 0, depth, noisy)
    assert normal_smoothness_loss(bottom_noise, K, keep).item() == pytest.approx(0.0, abs=1e-4)


# --- the combined loss ---


RIG_H, RIG_W = 48, 64  # at 24 x 32 the splatting blur hides a few cm of depth noise


def _rig(period: float = 0.8):
    """Three verged cameras looking at a textured slanted plane: (depth, ir, K, cam_to_rig)
    with V = 3, all float32."""
    K = intrinsics(RIG_H, RIG_W, 52.0)
    poses = [
        look_pose((-0.25, 0.0, 0.0), 6.0),
        look_pose((0.25, 0.0, 0.0), -6.0),
        look_pose((0.0, -0.2, 0.0), 0.0, -5.0),
    ]
    rendered = [render_plane(K, pose, (RIG_H, RIG_W), period=period) for pose in poses]
    depth = torch.cat([d for d, _ in rendered])
    ir = torch.cat([i for _, i in rendered])
    return depth, ir, K.float()[None].repeat(3, 1, 1), torch.stack(poses).float()


def test_true_depth_explains_the_other_views_better_than_noisy_depth():
    depth, ir, K, poses = _rig()
    mask = torch.ones_like(depth)
    loss = SelfSupervisedLoss()
    truth = loss(depth, depth, mask, ir, K, poses)
    noisy = loss(depth + 0.1 * torch.randn_like(depth), depth, mask, ir, K, poses)
    assert set(truth) == {"total", "photometric", "depth", "normal"}
    assert all(v.ndim == 0 and torch.isfinite(v) for v in truth.values())
    assert truth["photometric"] < 0.5 * noisy["photometric"]
    # 3 cm of noise moves pixels by ~0.1 px here: still measurably worse
    slightly = loss(depth + 0.03 * torch.randn_like(depth), depth, mask, ir, K, poses)
    assert truth["photometric"] < slightly["photometric"]
    assert truth["depth"].item() == 0.0 and noisy["depth"] > 0
    assert truth["normal"] < noisy["normal"]
    # a systematic offset is also caught by the photometric term (not by smoothness)
    shifted = loss(depth + 0.15, depth, mask, ir, K, poses)
    assert truth["photometric"] < shifted["photometric"]


def test_the_loss_stays_float32_under_bf16_autocast():
    # training runs the network under bf16 autocast; the splatting geometry must not follow
    depth, ir, K, poses = _rig()
    mask = torch.ones_like(depth)
    pred = depth + 0.02 * torch.randn_like(depth)
    loss = SelfSupervisedLoss()
    fp32 = loss(pred, depth, mask, ir, K, poses)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = loss(pred.bfloat16(), depth, mask, ir, K, poses)
    bf16_pred = pred.bfloat16().float()  # the only rounding allowed: the network's output
    expected = loss(bf16_pred, depth, mask, ir, K, poses)
    for term in fp32:
        assert mixed[term].dtype == torch.float32
        assert mixed[term].item() == pytest.approx(expected[term].item(), rel=1e-5), term


def test_terms_combine_with_the_papers_weights_and_can_be_disabled():
    depth, ir, K, poses = _rig()
    mask = torch.ones_like(depth)
    pred = (depth + 0.02 * torch.randn_like(depth)).requires_grad_()
    full = SelfSupervisedLoss()(pred, depth, mask, ir, K, poses)
    weighted = 0.85 * full["photometric"] + 0.1 * full["depth"] + 0.05 * full["normal"]
    assert full["total"].item() == pytest.approx(weighted.item(), rel=1e-6)

    p_d = SelfSupervisedLoss(normal=False)(pred, depth, mask, ir, K, poses)
    assert "normal" not in p_d
    expected = full["total"] - 0.05 * full["normal"]
    assert p_d["total"].item() == pytest.approx(expected.item(), rel=1e-6)
    p_only = SelfSupervisedLoss(depth=False, normal=False)(pred, depth, mask, ir, K, poses)
    assert set(p_only) == {"total", "photometric"}
    assert p_only["total"].item() == pytest.approx(0.85 * full["photometric"].item(), rel=1e-6)
    autoencoder = SelfSupervisedLoss(photometric=False, normal=False)
    d_only = autoencoder(pred, depth, mask, ir, K, poses)
    assert set(d_only) == {"total", "depth"}
    assert d_only["total"].item() == pytest.approx(0.1 * full["depth"].item(), rel=1e-6)

    full["total"].backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()
    assert (pred.grad != 0).float().mean() > 0.5

    reference = SelfSupervisedLoss(surface="reference")(depth, depth, mask, ir, K, poses)
    assert reference["normal"].item() == pytest.approx(0.0, abs=1e-5)
    with pytest.raises(ValueError):
        SelfSupervisedLoss(photometric=False, depth=False, normal=False)(
            pred, depth, mask, ir, K, poses
        )
    with pytest.raises(ValueError):
        SelfSupervisedLoss()(pred[:1], depth[:1], mask[:1], ir[:1], K[:1], poses[:1])


def test_masked_source_and_target_pixels_are_ignored():
    depth, ir, K, poses = _rig()
    mask = torch.ones_like(depth)
    mask[:, :, 10:24, 16:40] = 0  # e.g. a dropout region in every view
    loss = SelfSupervisedLoss()
    base = loss(depth, depth, mask, ir, K, poses)
    garbage = torch.where(mask > 0, depth, torch.full_like(depth, 0.4))
    changed = loss(garbage, torch.where(mask > 0, depth, 0.0), mask, ir, K, poses)
    for key in base:
        assert changed[key].item() == pytest.approx(base[key].item(), abs=1e-6), key


def test_moving_pixels_out_of_the_overlap_does_not_pay():
    """The scored pixels are where the sources land with the *input* depth: pushing a third
    of the predicted depths far away (so their splats leave the other views) must cost, not
    shrink the term to the easy pixels."""
    depth, ir, K, poses = _rig()
    mask = torch.ones_like(depth)
    gone = depth.clone()
    gone[..., :, : RIG_W // 3] = 50.0
    fixed = SelfSupervisedLoss(depth=False, normal=False)
    assert fixed(depth, depth, mask, ir, K, poses)["photometric"] < 0.5 * fixed(gone, depth, mask, ir, K, poses)["photometric"]  # fmt: skip
    moving = SelfSupervisedLoss(depth=False, normal=False, visibility="prediction")
    # where the prediction decides what is scored, the escape costs (almost) nothing
    assert moving(gone, depth, mask, ir, K, poses)["photometric"] < 2 * moving(depth, depth, mask, ir, K, poses)["photometric"]  # fmt: skip
