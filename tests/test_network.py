"""The partial-convolution U-Net: semantics, shapes, gradients, size, ONNX parity."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from conftest import data_file  # noqa: E402

from capture_service.training.network import (  # noqa: E402
    DenoiserNet,
    PartialUNet,
    count_macs,
    count_parameters,
    partial_conv2d,
)

REAL_FRAME = "d415_real/0_M11_depth_0.png"


def naive_partial_conv(x, mask, weight, stride, padding):
    """Liu et al.'s definition, one output pixel at a time."""
    n, _, h, w = x.shape
    c_out, _, k, _ = weight.shape
    xp = np.pad(x, ((0, 0), (0, 0), (padding, padding), (padding, padding)))
    mp = np.pad(mask, ((0, 0), (0, 0), (padding, padding), (padding, padding)))
    h_out = (h + 2 * padding - k) // stride + 1
    w_out = (w + 2 * padding - k) // stride + 1
    out = np.zeros((n, c_out, h_out, w_out))
    new_mask = np.zeros((n, 1, h_out, w_out))
    for b in range(n):
        for i in range(h_out):
            for j in range(w_out):
                win_x = xp[b, :, i * stride : i * stride + k, j * stride : j * stride + k]
                win_m = mp[b, :, i * stride : i * stride + k, j * stride : j * stride + k]
                covered = win_m.sum()
                if covered > 0:
                    new_mask[b, 0, i, j] = 1
                    for o in range(c_out):
                        out[b, o, i, j] = (weight[o] * win_x * win_m).sum() * (k * k) / covered
    return out, new_mask


@pytest.mark.parametrize("stride", [1, 2])
def test_partial_conv_matches_the_definition(stride):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 3, 9, 10)).astype(np.float32)
    mask = (rng.random((2, 1, 9, 10)) > 0.6).astype(np.float32)
    mask[1, :, :5, :] = 0  # a hole bigger than the window: zero output, zero mask there
    weight = rng.normal(size=(4, 3, 3, 3)).astype(np.float32)
    out, new_mask = partial_conv2d(
        torch.from_numpy(x), torch.from_numpy(mask), torch.from_numpy(weight), stride, 1
    )
    ref_out, ref_mask = naive_partial_conv(x, mask, weight, stride, 1)
    assert np.array_equal(new_mask.numpy(), ref_mask)
    assert np.allclose(out.numpy(), ref_out, atol=1e-4)
    assert (out.numpy()[ref_mask.repeat(4, axis=1) == 0] == 0).all()


def test_the_paper_sized_network():
    net = PartialUNet(ndf=8)
    assert count_parameters(net) == 467_152
    assert count_macs(net, 360, 640) == pytest.approx(9.56e9, rel=0.01)
    assert count_macs(net, 720, 1280) == pytest.approx(38.2e9, rel=0.01)
    assert count_parameters(PartialUNet(ndf=4)) < count_parameters(net) / 3


@pytest.mark.parametrize("shape", [(1, 1, 360, 640), (3, 1, 48, 64), (2, 1, 37, 51)])
def test_any_size_and_batch(shape):
    net = DenoiserNet(ndf=4).eval()
    depth = torch.rand(shape) * 4
    mask = (torch.rand(shape) > 0.5).float()
    with torch.no_grad():
        out = net(depth * mask, mask)
    assert out.shape == shape and torch.isfinite(out).all()


def test_invalid_pixels_do_not_leak_into_the_result():
    """Whatever sits under mask = 0 must not change any output."""
    net = DenoiserNet(ndf=4).eval()
    depth = torch.rand(1, 1, 64, 80) * 3 + 0.5
    mask = (torch.rand(1, 1, 64, 80) > 0.4).float()
    garbage = depth * mask + (1 - mask) * torch.rand(1, 1, 64, 80) * 100
    with torch.no_grad():
        a, b = net(depth * mask, mask), net(garbage, mask)
    assert torch.allclose(a, b, atol=1e-5)


def test_stateless_forward_gives_the_same_answer_twice_and_gradients_flow():
    net = DenoiserNet(ndf=4)
    d1 = torch.rand(1, 1, 32, 32)
    m1 = (d1 > 0.3).float()
    d2 = torch.rand(1, 1, 48, 40)
    m2 = (d2 > 0.7).float()
    with torch.no_grad():
        first = net(d1 * m1, m1)
        net(d2 * m2, m2)  # another size and mask in between must not leave state behind
        again = net(d1 * m1, m1)
    assert torch.equal(first, again)
    loss = (net(d1 * m1, m1) * m1).abs().mean()
    loss.backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def export(net, path: Path) -> None:
    depth = torch.rand(1, 1, 64, 64)
    mask = (depth > 0.5).float()
    axes = {0: "batch", 2: "height", 3: "width"}
    torch.onnx.export(
        net, (depth * mask, mask), str(path), input_names=["depth", "mask"],
        output_names=["denoised"], dynamic_axes={"depth": axes, "mask": axes, "denoised": axes},
        opset_version=17, dynamo=False,
    )  # fmt: skip


def real_frame() -> tuple[np.ndarray, np.ndarray]:
    mm = cv2.imread(str(data_file(REAL_FRAME)), cv2.IMREAD_UNCHANGED)
    assert mm is not None and mm.dtype == np.uint16 and mm.shape == (360, 640)
    depth = (mm.astype(np.float32) / 1000.0)[None, None]
    return depth, (depth > 0).astype(np.float32)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    net = DenoiserNet(ndf=8).eval()
    # An untrained network's output runs into the thousands; scale its last layer so that it
    # answers in metres, like a trained one, and 1e-4 m means what it says.
    depth, mask = real_frame()
    with torch.no_grad():
        peak = net(torch.from_numpy(depth), torch.from_numpy(mask)).abs().max()
        net.net.dec1_1.conv.weight.mul_(5.0 / peak)
    path = tmp_path_factory.mktemp("onnx") / "denoiser.onnx"
    export(net, path)
    return net, ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("shape", [(1, 1, 360, 640), (2, 1, 120, 200), (1, 1, 37, 51)])
def test_onnxruntime_matches_torch_on_sparse_depth(exported, shape):
    net, session = exported
    rng = np.random.default_rng(1)
    depth = (rng.random(shape) * 5).astype(np.float32)
    mask = (rng.random(shape) > 0.6).astype(np.float32)  # 60 % invalid, as on a D415
    depth *= mask
    with torch.no_grad():
        ref = net(torch.from_numpy(depth), torch.from_numpy(mask)).numpy()
    (out,) = session.run(None, {"depth": depth, "mask": mask})
    assert out.shape == shape
    assert np.abs(out - ref).max() < 1e-4


def test_onnxruntime_matches_torch_on_a_real_d415_frame(exported):
    net, session = exported
    depth, mask = real_frame()
    assert 0.5 < 1 - mask.mean() < 0.65  # the frame is about 59 % invalid
    with torch.no_grad():
        ref = net(torch.from_numpy(depth), torch.from_numpy(mask)).numpy()
    (out,) = session.run(None, {"depth": depth, "mask": mask})
    assert np.abs(out - ref).max() < 1e-4


# --- the residual and filtered forms --------------------------------------------------------------

from capture_service.training.network import FORMS, edge_aware_mean, neighbours  # noqa: E402


def sparse_scene(shape=(1, 1, 48, 64), seed=0):
    """A slanted plane with a nearer box in front of it, noisy, 40 % invalid."""
    g = torch.Generator().manual_seed(seed)
    n, _, h, w = shape
    y, x = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    clean = (2.0 + 0.01 * x + 0.005 * y).float().expand(n, 1, h, w).clone()
    clean[..., 10:30, 20:40] = 1.2  # a step edge of 0.8 m
    noisy = clean + 0.01 * torch.randn(shape, generator=g)
    mask = (torch.rand(shape, generator=g) > 0.4).float()
    return clean * mask, noisy * mask, mask


def test_the_residual_form_starts_as_the_identity():
    _, noisy, mask = sparse_scene()
    net = DenoiserNet(ndf=4, form="residual").eval()
    with torch.no_grad():
        assert torch.equal(net(noisy, mask), noisy)


def test_the_filtered_form_starts_as_its_edge_aware_filter():
    _, noisy, mask = sparse_scene()
    net = DenoiserNet(ndf=4, form="filtered").eval()
    with torch.no_grad():
        out = net(noisy, mask)
        assert torch.allclose(out, edge_aware_mean(noisy, mask), atol=1e-6)
        assert not torch.allclose(out, noisy, atol=1e-3)  # it does filter
    assert ((out == 0) == (mask == 0)).all()


def test_the_edge_aware_filter_smooths_surfaces_and_keeps_edges():
    clean, noisy, mask = sparse_scene()
    out = edge_aware_mean(noisy, mask)
    valid = mask > 0
    raw_err = (noisy - clean)[valid].abs().mean()
    assert (out - clean)[valid].abs().mean() < 0.6 * raw_err
    # no pixel of either side of the 0.8 m step is pulled towards the other
    assert (out - clean)[valid].abs().max() < 0.06


def test_neighbours_puts_each_window_pixel_in_its_channel():
    x = torch.arange(30.0).reshape(1, 1, 5, 6)
    n = neighbours(x, radius=1)
    assert n.shape == (1, 9, 5, 6)
    assert torch.equal(n[:, 4], x[:, 0])  # the centre
    assert n[0, 0, 2, 3] == x[0, 0, 1, 2] and n[0, 8, 2, 3] == x[0, 0, 3, 4]
    assert n[0, 0, 0, 0] == 0  # beyond the border


@pytest.mark.parametrize("form", FORMS)
def test_every_form_trains_and_keeps_holes_out(form):
    """A few steps of supervised training move every form towards the truth, and whatever
    sits under mask = 0 never changes the output."""
    torch.manual_seed(0)
    clean, noisy, mask = sparse_scene((2, 1, 48, 64))
    net = DenoiserNet(ndf=4, form=form)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)

    def loss() -> torch.Tensor:
        return ((net(noisy, mask) - clean).abs() * mask).sum() / mask.sum()

    first = float(loss())
    for _ in range(15):
        opt.zero_grad()
        value = loss()
        value.backward()
        opt.step()
    assert float(loss()) < first
    garbage = noisy + (1 - mask) * 50
    with torch.no_grad():
        assert torch.allclose(net(noisy, mask) * mask, net(garbage, mask) * mask, atol=1e-5)


def _output_weight(net):
    return net.net.out.weight if net.form == "fast" else net.net.dec1_1.conv.weight


@pytest.mark.parametrize("form", ["residual", "filtered", "chain", "guarded", "fast"])
def test_the_new_forms_export_and_match_onnxruntime(tmp_path, form):
    torch.manual_seed(1)
    net = DenoiserNet(ndf=4, form=form).eval()
    with torch.no_grad():  # a non-zero output layer, as after training
        _output_weight(net).normal_(0, 0.05)
    path = tmp_path / f"{form}.onnx"
    export(net, path)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    depth, mask = real_frame()
    with torch.no_grad():
        ref = net(torch.from_numpy(depth), torch.from_numpy(mask)).numpy()
    (out,) = session.run(None, {"depth": depth, "mask": mask})
    assert np.abs(out - ref).max() < 1e-4
    assert np.abs(ref - depth).max() > 1e-3  # the correction is not nothing


def test_the_filtered_form_keeps_float32_precision_under_bf16_autocast():
    """bfloat16 keeps about 1 cm of a 3 m depth: the filter and the sum must not use it."""
    _, noisy, mask = sparse_scene()
    noisy = noisy + 1.5 * mask  # 2.7-3.6 m
    net = DenoiserNet(ndf=4, form="filtered").eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(noisy, mask)
    assert out.dtype == torch.float32
    assert torch.allclose(out, edge_aware_mean(noisy, mask), atol=1e-5)


from capture_service.denoise.baselines import masked_median  # noqa: E402
from capture_service.training.network import (  # noqa: E402
    SORT9,
    classical_chain,
    disparity_smooth,
    erosions,
    masked_median3,
    window3,
)


def test_the_chain_form_starts_as_its_classical_chain():
    _, noisy, mask = sparse_scene()
    net = DenoiserNet(ndf=4, form="chain").eval()
    with torch.no_grad():
        out = net(noisy, mask)
    assert torch.allclose(out, classical_chain(noisy, mask), atol=1e-6)
    assert not torch.allclose(out, noisy, atol=1e-3)  # it does smooth
    assert ((out == 0) == (mask == 0)).all()


def test_the_disparity_smoother_never_averages_across_an_invalid_gap():
    """Two surfaces 2 cm apart (less than the smoother's range at 2 m, so weights alone
    would mix them) split by a one-pixel invalid column: neither side moves, however many
    passes."""
    depth = torch.full((1, 1, 20, 21), 2.0)
    depth[..., 11:] = 2.02
    depth[..., 10] = 0.0
    mask = (depth > 0).float()
    fb = torch.tensor(0.055 * 0.785 * 21)
    out = disparity_smooth(depth, mask, fb, passes=50, sigma_px=10.0)
    assert torch.allclose(out[..., :10], depth[..., :10], atol=1e-6)
    assert torch.allclose(out[..., 11:], depth[..., 11:], atol=1e-6)
    # joined, the same smoother does mix them: the gap is what keeps them apart
    joined = depth.clone()
    joined[..., 10] = 2.01
    mixed = disparity_smooth(joined, torch.ones_like(mask), fb, passes=50, sigma_px=10.0)
    assert (mixed[..., 0, 9] - 2.0).abs() > 1e-3


def test_the_disparity_smoother_smooths_more_where_a_stereo_camera_is_noisier():
    """Its range is in disparity: at 4 m a given depth noise is a quarter of the disparity
    noise it is at 2 m, so the same depth noise is smoothed there, and left alone nearer."""
    g = torch.Generator().manual_seed(3)
    noise = 0.02 * torch.randn((1, 1, 40, 40), generator=g)
    mask = torch.ones_like(noise)
    fb = torch.tensor(25.0)
    near, far = 1.0 + noise, 4.0 + noise
    gain_near = (disparity_smooth(near, mask, fb) - 1.0).std() / noise.std()
    gain_far = (disparity_smooth(far, mask, fb) - 4.0).std() / noise.std()
    assert gain_far < 0.5 < gain_near


def test_the_sorting_network_sorts_any_nine_values():
    """By the 0-1 principle a comparator network that sorts every 0/1 input sorts every
    input: all 512 of them, and random floats with ties."""
    for code in range(512):
        v = [float((code >> i) & 1) for i in range(9)]
        for i, j in SORT9:
            v[i], v[j] = min(v[i], v[j]), max(v[i], v[j])
        assert v == sorted(v), code
    rng = np.random.default_rng(0)
    for _ in range(200):
        v = list(rng.integers(0, 5, 9).astype(float))
        want = sorted(v)
        for i, j in SORT9:
            v[i], v[j] = min(v[i], v[j]), max(v[i], v[j])
        assert v == want


def test_window3_is_the_3x3_window_of_neighbours():
    x = torch.rand((2, 1, 7, 9))
    assert torch.equal(torch.cat(window3(x), 1), neighbours(x, 1))


def test_the_disparity_smoother_is_the_weighted_mean_it_documents():
    """Pixel by pixel: each pass replaces a valid pixel's disparity by the mean of its valid
    3x3 neighbours (itself included) weighted exp(-((disp_j - disp_i) / sigma)^2)."""
    rng = np.random.default_rng(7)
    depth = (1.0 + rng.random((12, 14))).astype(np.float32)
    depth[rng.random(depth.shape) < 0.25] = 0
    fb, sigma, passes = 20.0, 0.3, 3
    valid = depth > 0
    disp = np.where(valid, fb / np.maximum(depth, 0.05), 0.0)
    for _ in range(passes):
        new = np.zeros_like(disp)
        for y, x in zip(*np.nonzero(valid), strict=True):
            ys, xs = slice(max(y - 1, 0), y + 2), slice(max(x - 1, 0), x + 2)
            d, m = disp[ys, xs], valid[ys, xs]
            w = m * np.exp(-(((d - disp[y, x]) / sigma) ** 2))
            new[y, x] = (w * d).sum() / w.sum()
        disp = new
    want = np.where(valid, fb / np.where(valid, disp, 1.0), 0.0)
    t = torch.from_numpy(depth)[None, None]
    got = disparity_smooth(t, (t > 0).float(), torch.tensor(fb), passes, sigma)[0, 0].numpy()
    assert np.abs(got - want).max() < 1e-5


def test_the_masked_median_matches_the_numpy_baseline_and_ignores_holes():
    g = torch.Generator().manual_seed(4)
    depth = 1.0 + torch.rand((1, 1, 30, 40), generator=g)
    depth[torch.rand(depth.shape, generator=g) < 0.3] = 0
    mask = (depth > 0).float()
    ours = masked_median3(depth, mask)[0, 0].numpy()
    mm = np.rint(depth[0, 0].numpy() * 1000).astype(np.uint16)
    ref = masked_median(mm, 3).astype(np.float32) / 1000
    assert np.abs(np.rint(ours * 1000) / 1000 - ref).max() <= 1.5e-3
    assert ((ours == 0) == (mask[0, 0].numpy() == 0)).all()


def test_erosions_code_the_distance_to_the_nearest_invalid_pixel():
    mask = torch.ones((1, 1, 15, 15))
    mask[..., 7, 7] = 0
    e = erosions(mask, levels=3)  # (1, 3, 15, 15)
    assert e.shape == (1, 3, 15, 15)
    # the pixel 2 columns from the hole: within 1 and 2 px lies the hole, not within 3
    assert e[0, :, 7, 9].tolist() == [1.0, 0.0, 0.0]
    assert e[0, :, 7, 11].tolist() == [1.0, 1.0, 1.0]
    assert e[0, :, 0, 0].tolist() == [1.0, 1.0, 1.0]  # the border is not a hole


@pytest.mark.parametrize("form", ["chain", "fast"])
def test_the_chain_forms_keep_their_graph_width_dynamic(tmp_path, form):
    """f · baseline comes from the input's width inside the graph: an export traced at one
    size matches torch at others."""
    torch.manual_seed(2)
    net = DenoiserNet(ndf=4, form=form).eval()
    with torch.no_grad():
        _output_weight(net).normal_(0, 0.05)
    path = tmp_path / f"{form}.onnx"
    export(net, path)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for shape in ((1, 1, 40, 64), (2, 1, 72, 128), (1, 1, 37, 51)):
        _, noisy, mask = sparse_scene(shape)
        (out,) = session.run(None, {"depth": noisy.numpy(), "mask": mask.numpy()})
        with torch.no_grad():
            ref = net(noisy, mask).numpy()
        assert np.abs(out - ref).max() < 1e-4


def _edge_scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A box at 1.5 m in front of a wall at 3 m, small noise, every pixel valid, and one
    flying pixel on the box's edge line (halfway between the surfaces, no neighbour near)."""
    g = torch.Generator().manual_seed(3)
    depth = torch.full((1, 1, 40, 48), 3.0)
    depth[..., 12:28, 16:32] = 1.5
    depth = depth * (1 + 0.002 * torch.randn(depth.shape, generator=g))
    depth[..., 20, 16] = 2.25
    return depth, torch.ones_like(depth), classical_chain(depth, torch.ones_like(depth))


def test_the_guarded_form_keeps_edge_pixels_that_agree_with_a_neighbour_on_their_surface():
    """However wild the learned correction, a pixel at a depth edge with a neighbour within
    2 % of its depth ends within 2 % of the smoothed depth; the same weights in the chain
    form move such pixels further (so the rule, not the weights, keeps them); a flying pixel
    with no such neighbour still gets the correction."""
    depth, mask, base = _edge_scene()
    torch.manual_seed(5)
    chain = DenoiserNet(ndf=4, form="chain").eval()
    with torch.no_grad():
        chain.net.dec1_1.conv.weight.normal_(0, 0.5)
    guarded = DenoiserNet(ndf=4, form="guarded").eval()
    guarded.load_state_dict(chain.state_dict())
    with torch.no_grad():
        free, held = chain(depth, mask), guarded(depth, mask)
    d_n = neighbours(depth, 1)
    at_edge = d_n.amax(1, keepdim=True) - d_n.amin(1, keepdim=True) > 0.04 * depth
    at_edge[..., [0, -1], :] = at_edge[..., :, [0, -1]] = False  # zeros beyond the border
    agrees = ((d_n - depth).abs() < 0.02 * depth).sum(1, keepdim=True) > 1  # besides itself
    kept = at_edge & agrees
    assert kept.sum() > 50
    assert ((held - base).abs()[kept] <= 0.02 * depth[kept] + 1e-5).all()
    assert ((free - base).abs()[kept] > 0.02 * depth[kept]).sum() > 10
    fly = (..., 20, 16)
    assert not agrees[fly] and at_edge[fly]
    assert held[fly] == free[fly] and abs(float(held[fly] - depth[fly])) > 0.05
    assert torch.equal(held[~at_edge], free[~at_edge])  # off edges the forms are the same


def test_a_training_crop_sees_the_smoother_of_its_whole_frame():
    """The smoother works in disparity pixels, which scale with the frame's width: a crop
    given its frame's width gets the whole frame's smoothing (away from the crop's border,
    beyond the smoother's reach); taken for a frame of its own it would be smoothed less."""
    g = torch.Generator().manual_seed(6)
    mask = (torch.rand(1, 1, 48, 640, generator=g) > 0.2).float()
    noisy = (2.0 + 0.04 * torch.randn(mask.shape, generator=g)) * mask  # a wall at 2 m
    net = DenoiserNet(ndf=4, form="chain").eval()  # untrained: the smoother itself
    with torch.no_grad():
        whole = net(noisy, mask)[..., 12:36, 212:268]
        crop = noisy[..., :, 200:280], mask[..., :, 200:280]
        told = net(*crop, full_width=640)[..., 12:36, 12:68]
        alone = net(*crop)[..., 12:36, 12:68]
    assert torch.allclose(told, whole, atol=1e-6)
    assert float((alone - whole).abs().max()) > 0.005


def _box_scene(shape=(1, 1, 64, 96), seed=4):
    """A box at 1.2 m in front of a wall at 2.4 m, 2 mm noise, 10 % invalid: clean, noisy,
    mask."""
    g = torch.Generator().manual_seed(seed)
    clean = torch.full(shape, 2.4)
    clean[..., 16:48, 24:72] = 1.2
    mask = (torch.rand(shape, generator=g) > 0.1).float()
    noisy = clean * (1 + 0.002 * torch.randn(shape, generator=g))
    return clean * mask, noisy * mask, mask


def test_the_fast_form_smooths_surfaces_and_keeps_edges_where_the_input_puts_them():
    """Untrained (its correction starts at zero), the fast form is the half-resolution
    smoother brought back to full resolution by the edge-aware upsampling: noise on the
    surfaces drops, no pixel beside the box's edge is moved towards the other surface, and
    invalid pixels stay invalid."""
    clean, noisy, mask = _box_scene()
    net = DenoiserNet(ndf=4, form="fast").eval()
    with torch.no_grad():
        out = net(noisy, mask)
    valid = mask > 0
    err_in, err_out = (noisy - clean)[valid], (out - clean)[valid]
    assert float(err_out.square().mean().sqrt()) < 0.6 * float(err_in.square().mean().sqrt())
    # no pixel mixes the two surfaces: each stays within 1 % of its own
    assert ((out - clean).abs()[valid] < 0.01 * clean[valid]).all()
    assert torch.equal(out == 0, mask == 0)


def test_the_fast_form_is_a_twentieth_of_the_full_model_or_less():
    """At most 0.5 GMAC per 640x360 frame, against the full model's 10."""
    fast, full = DenoiserNet(ndf=8, form="fast"), DenoiserNet(ndf=8, form="guarded")
    assert count_macs(fast, 360, 640) <= 0.5e9
    assert count_macs(full, 360, 640) == pytest.approx(10.18e9, rel=0.01)
    assert count_macs(fast, 360, 640) == pytest.approx(0.082e9, rel=0.02)


def test_the_fast_forms_written_out_operators_compute_what_they_replace():
    """The bilinear doubling as a transposed convolution and the softmax mix written out
    over the 4 candidates equal torch's own operators, borders and excluded candidates
    included."""
    import torch.nn.functional as F

    from capture_service.training.network import _softmax_mix, _up_bilinear

    gen = torch.Generator().manual_seed(3)
    for shape in ((1, 1, 1, 1), (2, 1, 5, 7), (1, 1, 23, 40)):
        x = torch.randn(shape, generator=gen) * 10
        expected = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        assert torch.allclose(_up_bilinear(x), expected, atol=1e-5)
    scores = torch.randn(2, 4, 4, 6, 8, generator=gen) * 20
    scores[:, :, 1][scores[:, :, 1] > 0] = -1e9  # excluded candidates
    scores[0, 0, :, 0, 0] = -1e9  # a pixel with none left: the plain mean, as softmax
    values = torch.rand(2, 4, 4, 6, 8, generator=gen) * 50
    expected = (torch.softmax(scores, dim=2) * values).sum(2)
    assert torch.allclose(_softmax_mix(scores, values), expected, rtol=1e-5, atol=1e-4)
