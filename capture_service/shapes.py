"""Checking array shapes at the entry of numeric code, numpy arrays and torch tensors alike.

Shapes are written as in the docstrings: `"H W"`, `"B 1 H W"`, `"B 3 3"`. A letter names a
size that must be the same wherever the name recurs (within one call, and across calls that
share `sizes`); a number fixes it; `*` takes any size.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["ShapeError", "check_shape"]


class ShapeError(ValueError):
    """An array whose shape is not the one the code documents."""


def check_shape(
    name: str, array: Any, dims: str, sizes: dict[str, int] | None = None, dtype: Any = None
) -> dict[str, int]:
    """Raise ShapeError unless `array` has the shape `dims` (and the dtype `dtype`, numpy's or
    torch's, compared by name); return the sizes bound to the letters, merged into `sizes`.

    `sizes = check_shape("depth", depth, "H W", dtype=np.uint16)`, then
    `check_shape("mask", mask, "H W", sizes)` requires the mask to be as large.
    """
    want = dims.split()
    shape = tuple(getattr(array, "shape", ()))
    bound = {} if sizes is None else sizes
    wrong = len(shape) != len(want)
    if not wrong:
        new: dict[str, int] = {}
        for dim, size in zip(want, shape, strict=True):
            if dim == "*":
                continue
            if dim.isdigit():
                wrong = wrong or size != int(dim)
                continue
            expected = bound.get(dim, new.get(dim))
            if expected is None:
                new[dim] = int(size)
            elif size != expected:
                wrong = True
        if not wrong:
            bound.update(new)
    if wrong:
        known = ", ".join(f"{k}={v}" for k, v in bound.items())
        raise ShapeError(
            f"{name} must be ({', '.join(want)})"
            + (f" with {known}" if known else "")
            + f", got {type(array).__name__} of shape {shape}"
        )
    if dtype is not None:
        got, expected_type = _dtype_name(getattr(array, "dtype", None)), _dtype_name(dtype)
        if got != expected_type:
            raise ShapeError(f"{name} must be {expected_type} ({', '.join(want)}), got {got} {shape}")  # fmt: skip
    return bound


def _dtype_name(dtype: Any) -> str:
    """numpy's name of a dtype ("uint16"), or torch's without its prefix ("float32")."""
    text = str(dtype)
    if text.startswith("torch."):
        return text.removeprefix("torch.")
    try:
        return np.dtype(dtype).name
    except TypeError:
        return text
