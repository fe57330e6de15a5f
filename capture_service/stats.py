"""Small statistics shared by the service, the denoise stage, the viewer and `listen`."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = ["percentile"]


def percentile(values: Iterable[float], q: float) -> float | None:
    """The `q`-th percentile (0-100) of `values`, linearly interpolated (numpy's default);
    None when there are none."""
    data = np.asarray(list(values), dtype=np.float64)  # a copy: writers may append meanwhile
    if data.size == 0:
        return None
    return float(np.percentile(data, q))
