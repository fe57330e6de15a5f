"""The shape check at the entry of the numeric code: what it binds, what it refuses, and that
the entry points use it (a mismatched array is one clear message, not a broadcast)."""

from __future__ import annotations

import numpy as np
import pytest

from capture_service.denoise.regions import region_masks
from capture_service.shapes import ShapeError, check_shape


def test_letters_bind_sizes_numbers_fix_them_and_a_star_takes_any():
    sizes = check_shape("depth", np.zeros((360, 640), np.uint16), "H W", dtype=np.uint16)
    assert sizes == {"H": 360, "W": 640}
    check_shape("mask", np.zeros((360, 640), bool), "H W", sizes)
    check_shape("ir", np.zeros((360, 640, 3), np.uint8), "H W 3", sizes)
    check_shape("values", np.zeros((2, 5, 360, 640)), "B * H W", sizes)
    assert sizes == {"H": 360, "W": 640, "B": 2}
    with pytest.raises(ShapeError, match=r"mask must be \(H, W\) with H=360, W=640, B=2, got ndarray of shape \(360, 641\)"):  # fmt: skip
        check_shape("mask", np.zeros((360, 641), bool), "H W", sizes)
    with pytest.raises(ShapeError, match=r"T must be \(4, 4\)"):
        check_shape("T", np.eye(3), "4 4")
    with pytest.raises(ShapeError, match=r"got ndarray of shape \(360,\)"):
        check_shape("depth", np.zeros(360), "H W")
    with pytest.raises(ShapeError, match="depth must be uint16 \\(H, W\\), got float32"):
        check_shape("depth", np.zeros((4, 4), np.float32), "H W", dtype=np.uint16)
    # a refused array binds nothing
    fresh: dict[str, int] = {}
    with pytest.raises(ShapeError):
        check_shape("x", np.zeros((3, 4)), "N N", fresh)
    assert fresh == {}


def test_torch_tensors_are_checked_alike():
    torch = pytest.importorskip("torch")
    sizes = check_shape("K", torch.zeros(2, 3, 3), "B 3 3", dtype=torch.float32)
    with pytest.raises(ShapeError, match=r"T must be \(B, 4, 4\) with B=2"):
        check_shape("T", torch.zeros(3, 4, 4), "B 4 4", sizes)
    with pytest.raises(ShapeError, match="must be float64"):
        check_shape("K", torch.zeros(2, 3, 3), "B 3 3", dtype=torch.float64)


def test_entry_points_refuse_arrays_that_do_not_match():
    raw = np.full((36, 64), 1000, np.uint16)
    with pytest.raises(ValueError, match=r"truth must be \(H, W\) with H=36, W=64"):
        region_masks(raw, raw[:, :-1])
    torch = pytest.importorskip("torch")
    from capture_service.training.splatting import forward_splat

    depth = torch.ones(1, 1, 8, 8)
    K = torch.eye(3)[None]
    with pytest.raises(ValueError, match=r"T_tgt_src must be \(B, 4, 4\) with B=1"):
        forward_splat(depth, depth, depth, K, K, torch.eye(3)[None], (8, 8), 1.0)
