"""Board views from a running service: synchronised IR sets taken over Zenoh for `calibrate`."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from capture_service.client import CaptureClient, ImageMessage
from capture_service.errors import UserError

__all__ = ["IrSet", "live_ir_sets"]

IrSet = dict[str, npt.NDArray[np.uint8]]  # camera -> (H, W) IR image of one synchronised set


def live_ir_sets(
    client: CaptureClient,
    rig: str,
    count: int,
    interval_s: float,
    progress: Callable[[int, int], None] | None = None,
    where: str = "the network",
) -> tuple[list[IrSet], str | None]:
    """`count` complete IR sets of the service of `rig` (any rig with "*"), at most one per
    `interval_s` seconds, and the calibration file its cameras name (None when built in).

    Raises UserError when no service answers (on `where`, for the message), or when the sets do not all arrive in time
    (30 s plus a second and an interval per set)."""
    statuses = client.health(rig, timeout=5.0)
    if not statuses:
        raise UserError(f"calibrate: no capture service answered on {where}; start one, or pass --recording DIR")  # fmt: skip
    rig_name = statuses[0].rig
    cameras = sorted(statuses[0].cameras)
    info = client.camera_info(rig_name, cameras[0]) or {}
    key = f"{client.prefix}/{rig_name}/*/ir"
    stream = client.subscribe(key, buffer=4 * len(cameras) + 8)
    sets: list[IrSet] = []
    pending: dict[int, IrSet] = {}
    next_take = time.monotonic()
    deadline = time.monotonic() + 30 + count * (interval_s + 1)
    while len(sets) < count:
        if time.monotonic() > deadline:
            raise UserError(f"calibrate: {len(sets)} of {count} complete IR sets arrived on {key}; is every camera streaming?")  # fmt: skip
        msg = stream.get(timeout=0.5)
        if not isinstance(msg, ImageMessage) or time.monotonic() < next_take:
            continue
        group = pending.setdefault(msg.meta["set"], {})
        group[msg.meta["camera"]] = msg.image.copy()
        if len(group) == len(cameras):
            sets.append(group)
            pending.clear()
            next_take = time.monotonic() + interval_s
            if progress is not None:
                progress(len(sets), count)
        elif len(pending) > 8:
            pending.pop(min(pending))
    return sets, info.get("calibration") or None
