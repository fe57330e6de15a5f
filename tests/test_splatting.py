"""Forward splatting: camera geometry, bilinear splatting and its gradients, rendering a
known synthetic scene from one camera into another, the soft z-buffer."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest

torch = pytest.importorskip("torch")

from capture_service.training.losses import photometric_loss  # noqa: E402
from capture_service.training.splatting import (  # noqa: E402
    deproject,
    fov_weights,
    project,
    splat,
    splat_view,
    transform,
)

H, W = 48, 64
SIGMA = 1.5  # the paper's exp(-2 z / d_max) with d_max = 3 m


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


# --- a synthetic scene: a textured plane seen by posed pinhole cameras, rendered exactly ---


def intrinsics(h: int = H, w: int = W, f: float = 50.0) -> torch.Tensor:
    """`(3, 3)` float64, principal point at the image centre."""
    return torch.tensor(
        [[f, 0.0, (w - 1) / 2], [0.0, 0.9 * f, (h - 1) / 2], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )


def look_pose(position: tuple[float, float, float], yaw_deg: float, pitch_deg: float = 0.0):
    """`(4, 4)` float64 camera -> rig pose: a camera at `position`, turned by yaw (about y)
    and pitch (about x)."""
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    ry = torch.tensor(
        [[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]],
        dtype=torch.float64,
    )
    rx = torch.tensor(
        [[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]],
        dtype=torch.float64,
    )
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3] = ry @ rx
    pose[:3, 3] = torch.tensor(position, dtype=torch.float64)
    return pose


def render_plane(
    K: torch.Tensor,
    pose: torch.Tensor,
    hw: tuple[int, int] = (H, W),
    point: tuple[float, float, float] = (0.0, 0.0, 2.0),
    normal: tuple[float, float, float] = (0.3, -0.2, -1.0),
    period: float = 0.8,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth (z, metres) and texture in [0, 1] of the plane through `point` with `normal`
    (rig frame), seen by the camera `K`, `pose` (camera -> rig): `(1, 1, H, W)` float32 each.
    The texture is a smooth function of the position on the plane, so every camera sees the
    same surface pattern."""
    h, w = hw
    n = torch.tensor(normal, dtype=torch.float64)
    n = n / n.norm()
    p0 = torch.tensor(point, dtype=torch.float64)
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    rays = torch.stack((u, v, torch.ones_like(u)), -1) @ torch.linalg.inv(K).T  # z = 1
    rays_rig = rays @ pose[:3, :3].T
    depth = ((p0 - pose[:3, 3]) @ n) / (rays_rig @ n)  # ray parameter = z, as ray z is 1
    hit = pose[:3, 3] + depth[..., None] * rays_rig
    a = torch.linalg.cross(n, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    a = a / a.norm()
    b = torch.linalg.cross(n, a)
    s, t = (hit - p0) @ a, (hit - p0) @ b
    k = 2 * math.pi / period
    texture = (
        0.5 + 0.25 * torch.sin(k * s) * torch.cos(k * t / 1.3) + 0.1 * torch.sin(k * (s + t) / 0.6)
    )
    return depth.float()[None, None], texture.float()[None, None]


def two_views(period: float = 0.8):
    """Two cameras 30 cm apart, verged on the plane: (depth_a, ir_a, depth_b, ir_b, K
    (1, 3, 3), T_b_a (1, 4, 4)) float32."""
    K = intrinsics()
    pose_a = look_pose((-0.15, 0.0, 0.0), 4.0)
    pose_b = look_pose((0.15, 0.05, 0.0), -4.0, 2.0)
    depth_a, ir_a = render_plane(K, pose_a, period=period)
    depth_b, ir_b = render_plane(K, pose_b, period=period)
    T_b_a = (torch.linalg.inv(pose_b) @ pose_a).float()[None]
    return depth_a, ir_a, depth_b, ir_b, K.float()[None], T_b_a


# --- geometry ---


def test_deproject_known_pixels():
    K = torch.tensor([[[100.0, 0.0, 10.0], [0.0, 50.0, 5.0], [0.0, 0.0, 1.0]]])
    depth = torch.full((1, 1, 12, 24), 2.0)
    points = deproject(depth, K)
    assert points.shape == (1, 3, 12, 24)
    # the principal point (u=10, v=5) lies on the optical axis
    assert torch.allclose(points[0, :, 5, 10], torch.tensor([0.0, 0.0, 2.0]), atol=1e-6)
    # pixel (u=20, v=0): x = (20 - 10) / 100 * 2 (right), y = (0 - 5) / 50 * 2 (up is -y)
    assert torch.allclose(points[0, :, 0, 20], torch.tensor([0.2, -0.2, 2.0]), atol=1e-6)


def test_project_deproject_round_trip():
    K = intrinsics().float()[None].repeat(2, 1, 1)
    depth = 0.5 + 3 * torch.rand(2, 1, H, W)
    uv, z = project(deproject(depth, K), K)
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij"
    )
    assert torch.allclose(uv[:, 0], u.expand(2, H, W), atol=1e-3)
    assert torch.allclose(uv[:, 1], v.expand(2, H, W), atol=1e-3)
    assert torch.allclose(z, depth, atol=1e-5)


def test_transform_then_inverse_and_explicit_form():
    pose = look_pose((0.3, -0.1, 0.2), 20.0, -10.0).float()[None]
    points = torch.randn(1, 3, 6, 7)
    moved = transform(points, pose)
    expected = torch.einsum("ij,bjhw->bihw", pose[0, :3, :3], points) + pose[0, :3, 3, None, None]
    assert torch.allclose(moved, expected, atol=1e-6)
    assert torch.allclose(transform(moved, torch.linalg.inv(pose)), points, atol=1e-5)


# --- splat ---


def test_splat_integer_and_fractional_coordinates():
    values = torch.tensor([[[[3.0, 5.0]]]])  # (1, 1, 1, 2): two source pixels
    weights = torch.tensor([[[[2.0, 1.0]]]])
    # pixel 0 lands between columns 1, 2 and rows 2, 3; pixel 1 exactly on (u=0, v=0)
    uv = torch.tensor([[[[1.25, 0.0]], [[2.5, 0.0]]]])  # (1, 2, 1, 2)
    accum, weight_sum = splat(values, uv, weights, (4, 3))
    expected_w = torch.zeros(4, 3)
    expected_w[2, 1] = 2 * 0.75 * 0.5
    expected_w[2, 2] = 2 * 0.25 * 0.5
    expected_w[3, 1] = 2 * 0.75 * 0.5
    expected_w[3, 2] = 2 * 0.25 * 0.5
    expected_w[0, 0] = 1.0
    assert torch.allclose(weight_sum[0, 0], expected_w)
    expected_a = expected_w * 3.0
    expected_a[0, 0] = 5.0
    assert torch.allclose(accum[0, 0], expected_a)


def test_splat_drops_off_image_zero_weight_and_non_finite_pixels():
    values = torch.ones(1, 2, 1, 6)
    weights = torch.tensor([[[[1.0, 1.0, 1.0, 0.0, 1.0, 1.0]]]])
    u = torch.tensor([-1.5, 7.2, 1.0, 2.0, float("nan"), -0.5])
    v = torch.tensor([1.0, 1.0, float("inf"), 2.0, 1.0, 1.0])
    uv = torch.stack((u, v)).reshape(1, 2, 1, 6)
    accum, weight_sum = splat(values, uv, weights, (3, 5))
    # only the last pixel lands (half on column 0 of row 1: its left corners are off-image)
    expected = torch.zeros(3, 5)
    expected[1, 0] = 0.5
    assert torch.equal(weight_sum[0, 0], expected)
    assert torch.equal(accum[0, 0], expected) and torch.equal(accum[0, 1], expected)
    assert torch.isfinite(accum).all()


def test_splat_gradcheck_float64():
    values = torch.rand(1, 2, 2, 3, dtype=torch.float64, requires_grad=True)
    weights = (0.5 + torch.rand(1, 1, 2, 3, dtype=torch.float64)).requires_grad_()
    # fractional parts in (0.2, 0.8): finite differences never cross a pixel boundary
    base = torch.randint(0, 3, (1, 2, 2, 3)).double()
    uv = (base + 0.2 + 0.6 * torch.rand(1, 2, 2, 3, dtype=torch.float64)).requires_grad_()

    def both(values, uv, weights):
        return splat(values, uv, weights, (4, 4))

    assert torch.autograd.gradcheck(both, (values, uv, weights))
    accum, weight_sum = both(values, uv, weights)
    (accum.square().sum() + weight_sum.square().sum()).backward()
    assert uv.grad is not None and uv.grad.abs().sum() > 0


# --- splat_view ---


def test_identity_pose_and_true_depth_reproduce_the_view():
    depth, ir, *_ = two_views()
    K = intrinsics().float()[None]
    warped, confidence = splat_view(
        ir, depth, torch.ones_like(depth), K, K, torch.eye(4)[None], (H, W), SIGMA
    )
    assert (confidence > 0).all()
    assert torch.allclose(warped, ir, atol=1e-4)


def test_warping_a_plane_between_two_cameras_reproduces_the_target():
    depth_a, ir_a, depth_b, ir_b, K, T_b_a = two_views(period=0.8)
    mask = torch.ones_like(depth_a)
    warped, confidence = splat_view(ir_a, depth_a, mask, K, K, T_b_a, (H, W), SIGMA)
    landed = confidence > 1e-3
    assert 0.9 < landed.float().mean() < 1.0  # the views overlap, not completely
    error = (warped - ir_b).abs()[landed]
    # bilinear forward splatting is a local (±1 px) weighted average: small residual blur
    assert error.mean() < 0.01
    assert error.quantile(0.95) < 0.03
    assert (confidence == 0).any() and (warped[confidence == 0] == 0).all()

    # the geometry itself: the splatted target-camera z is the target's own depth
    z_b = transform(deproject(depth_a, K), T_b_a)[:, 2:3]
    warped_z, _ = splat_view(z_b, depth_a, mask, K, K, T_b_a, (H, W), SIGMA)
    assert (warped_z - depth_b).abs()[landed].mean() < 2e-3

    # and a wrong depth renders a worse image
    wrong, wrong_conf = splat_view(ir_a, depth_a + 0.2, mask, K, K, T_b_a, (H, W), SIGMA)
    wrong_landed = wrong_conf > 1e-3
    assert (wrong - ir_b).abs()[wrong_landed].mean() > 3 * error.mean()


def _two_surfaces_on_one_ray(depth_far: float = 2.0):
    """A source camera 0.2 m to the right of the target sees two points on the target's
    central ray, at z = 1 m (value 1) and `depth_far` (value 0), at integer pixels."""
    f, cx, cy = 20.0, 16.0, 12.0
    K = torch.tensor([[[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]])
    baseline = 0.2
    T_tgt_src = torch.eye(4)[None]
    T_tgt_src[0, 0, 3] = baseline  # p_tgt = p_src + (b, 0, 0): source sits at x = +b
    depth = torch.zeros(1, 1, 24, 32)
    values = torch.full((1, 1, 24, 32), 0.5)
    near_u = int(cx - f * baseline / 1.0)  # 12
    far_u = cx - f * baseline / depth_far
    assert far_u == int(far_u)
    depth[0, 0, int(cy), near_u] = 1.0
    values[0, 0, int(cy), near_u] = 1.0
    depth[0, 0, int(cy), int(far_u)] = depth_far
    values[0, 0, int(cy), int(far_u)] = 0.0
    return values, depth, (depth > 0).float(), K, T_tgt_src, (int(cy), int(cx))


def test_soft_z_buffer_the_nearer_surface_dominates():
    values, depth, mask, K, T, (row, col) = _two_surfaces_on_one_ray()
    # exactly the normalised exp(-z / sigma) mix (FoV weights off)
    warped, confidence = splat_view(values, depth, mask, K, K, T, (24, 32), SIGMA, fov_power=0)
    near_w, far_w = math.exp(-1.0 / SIGMA), math.exp(-2.0 / SIGMA)
    assert warped[0, 0, row, col].item() == pytest.approx(near_w / (near_w + far_w), abs=1e-5)
    assert confidence[0, 0, row, col].item() == pytest.approx(near_w + far_w, abs=1e-5)
    assert confidence.sum().item() == pytest.approx(near_w + far_w, abs=1e-5)  # nothing else
    # with the FoV weights on, still nearer-dominated
    warped, _ = splat_view(values, depth, mask, K, K, T, (24, 32), SIGMA)
    assert warped[0, 0, row, col] > 0.6
    # a harder buffer all but hides the far surface
    warped, _ = splat_view(values, depth, mask, K, K, T, (24, 32), 0.1)
    assert warped[0, 0, row, col] > 0.9999


def test_points_behind_the_target_and_masked_pixels_add_nothing():
    depth_a, ir_a, _, _, K, _ = two_views()
    behind = torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0]))[None]  # z -> -z (and a mirror)
    _, confidence = splat_view(ir_a, depth_a, torch.ones_like(depth_a), K, K, behind, (H, W), 1.0)
    assert (confidence == 0).all()
    _, confidence = splat_view(
        ir_a, depth_a, torch.zeros_like(depth_a), K, K, torch.eye(4)[None], (H, W), 1.0
    )
    assert (confidence == 0).all()


def test_fov_weights_fall_towards_the_borders():
    weights = fov_weights(intrinsics().float()[None], (H, W))
    assert weights.shape == (1, 1, H, W)
    centre = weights[0, 0, H // 2, W // 2]
    assert centre == pytest.approx(1.0, abs=1e-3)
    assert weights[0, 0, H // 2, 0] < centre and weights[0, 0, 0, W // 2] < centre
    assert weights[0, 0, 0, 0] < weights[0, 0, H // 2, 0]
    assert (fov_weights(intrinsics().float()[None], (H, W), power=0.0) == 1).all()


def test_gradients_reach_the_source_depth():
    depth_a, ir_a, _, ir_b, K, T_b_a = two_views(period=0.5)
    noisy = (depth_a + 0.02 * torch.randn_like(depth_a)).requires_grad_()
    mask = torch.ones_like(depth_a)
    warped, confidence = splat_view(ir_a, noisy, mask, K, K, T_b_a, (H, W), SIGMA)
    loss = photometric_loss(warped, ir_b, (confidence > 1e-3).float())
    loss.backward()
    assert noisy.grad is not None
    assert torch.isfinite(noisy.grad).all()
    assert (noisy.grad != 0).float().mean() > 0.5
