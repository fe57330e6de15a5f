"""Training data from the procedural worlds: a pool of rendered worlds, fresh sensor noise on
every draw.

Rendering a world's four views costs about 0.1 s and the sensor model 2 ms a view, so the pool
keeps a few clean renders and replaces one every few draws: every batch gets new noise, and the
worlds turn over fast enough that no crop is seen twice with the same noise.

Seeds: training worlds take seeds from `TRAIN_SEED_BASE` up, validation and evaluation ones
from their own bases (`capture_service.denoise.benchmark`), so no world is in two splits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from capture_service.multiview import WorldSet
from capture_service.sources.mock.worlds import (
    TRAIN_FAMILIES,
    TRAIN_NOISE,
    CleanView,
    WorldRenderer,
)

__all__ = ["TRAIN_SEED_BASE", "Batch", "WorldPool", "world_batch"]

TRAIN_SEED_BASE = 1_000_000


@dataclass
class Batch:
    """Tensors of one training step, metres; `truth` is for supervised training and validation
    only, never for the self-supervised loss."""

    depth: torch.Tensor  # (B, 1, H, W), 0 = invalid
    mask: torch.Tensor  # (B, 1, H, W)
    truth: torch.Tensor  # (B, 1, H, W), 0 = unknown
    # (B, C, H, W) in [0, 1], the photometric term's images: IR (C = 1) or colour registered
    # to depth (C = 3)
    images: torch.Tensor
    K: torch.Tensor  # (B, 3, 3)
    T_rig_camera: torch.Tensor  # (B, 4, 4)
    # the width of the frames these were cropped from: the chain forms' smoother works in
    # disparity pixels, which scale with it (`DenoiserNet.forward`)
    full_width: int | None = None


class WorldPool:
    """Rendered training worlds, turned over as they are drawn from."""

    def __init__(
        self,
        rng: np.random.Generator,
        size: int = 8,
        refresh_every: int = 4,
        width: int = 640,
        height: int = 360,
        families: tuple[str, ...] = TRAIN_FAMILIES,
        noise: tuple[str, ...] = TRAIN_NOISE,
        state: dict[str, object] | None = None,
    ) -> None:
        """A pool of `size` fresh worlds, or the one `state` (from `state()`) describes."""
        self.rng = rng
        self.renderer = WorldRenderer(width, height)
        self.families, self.noise = families, noise
        self.refresh_every = refresh_every
        if state is not None:
            self.restore(state)
            return
        self._next_seed = TRAIN_SEED_BASE + int(rng.integers(0, 1 << 30))
        self._pool = [self._render() for _ in range(size)]
        self._draws = 0

    def _render(self, family: str | None = None, seed: int | None = None) -> tuple[str, int, list[CleanView]]:  # fmt: skip
        if family is None or seed is None:
            family = self.families[int(self.rng.integers(len(self.families)))]
            seed = self._next_seed
            self._next_seed += 1
        return family, seed, self.renderer.clean(family, seed)

    def state(self) -> dict[str, object]:
        """What `restore` needs to go on exactly as this pool would (with the generator's own
        state saved beside it)."""
        return {
            "worlds": [(family, seed) for family, seed, _ in self._pool],
            "draws": self._draws,
            "next_seed": self._next_seed,
        }

    def restore(self, state: dict[str, object]) -> None:
        worlds = state["worlds"]
        assert isinstance(worlds, list)
        self._pool = [self._render(str(f), int(s)) for f, s in worlds]
        self._draws = int(str(state["draws"]))
        self._next_seed = int(str(state["next_seed"]))

    def draw(self, one_view: bool = False) -> WorldSet:
        """One world of the pool with a fresh draw of sensor noise: every camera, or one
        camera at random (the sensor model costs a few ms a view)."""
        self._draws += 1
        if self._draws % self.refresh_every == 0:
            self._pool[int(self.rng.integers(len(self._pool)))] = self._render()
        family, seed, clean = self._pool[int(self.rng.integers(len(self._pool)))]
        if one_view:
            k = int(self.rng.integers(len(clean)))
            clean = clean[k : k + 1]
        noise = self.noise[int(self.rng.integers(len(self.noise)))]
        return self.renderer.noisy(clean, noise, self.rng, family, seed)

    def crops(self, batch: int, crop: int) -> Batch:
        """`batch` random square crops of random views (supervised training)."""
        depth, truth, ir, K, T = [], [], [], [], []
        for _ in range(batch):
            (view,) = self.draw(one_view=True).views
            h, w = view.depth.shape
            y = int(self.rng.integers(0, h - crop + 1))
            x = int(self.rng.integers(0, w - crop + 1))
            depth.append(view.depth[y : y + crop, x : x + crop])
            truth.append(view.truth[y : y + crop, x : x + crop])
            ir.append(view.ir[y : y + crop, x : x + crop])
            k = view.intrinsics.matrix()
            k[0, 2] -= x
            k[1, 2] -= y
            K.append(k)
            T.append(view.T_rig_camera)
        return _batch(depth, truth, ir, K, T, full_width=w)


def world_batch(
    world: WorldSet,
    crop: tuple[int, int] | None = None,
    rng: np.random.Generator | None = None,
    color: list[npt.NDArray[np.uint8]] | None = None,
) -> Batch:
    """Every view of one synchronised set (self-supervised training): whole, or the same
    `crop` (H, W) window of every view, placed at random by `rng`, with the intrinsics moved
    to match. The cameras look at one capture volume, so one window overlaps in all views;
    full resolution keeps the noise what the sensor makes, which half-size images would not.
    `color`: per view, `(H, W, 3)` RGB registered to depth, the photometric images in place
    of the IR."""
    v = world.views
    depth, truth = [x.depth for x in v], [x.truth for x in v]
    images = [x.ir for x in v] if color is None else list(color)
    if len(images) != len(v) or any(
        i.shape[:2] != d.shape for i, d in zip(images, depth, strict=True)
    ):
        raise ValueError("one photometric image per view, of its depth's size")
    K = [x.intrinsics.matrix() for x in v]
    full_width = depth[0].shape[1]
    if crop is not None:
        h, w = depth[0].shape
        ch, cw = min(crop[0], h), min(crop[1], w)
        r = rng if rng is not None else np.random.default_rng()
        y, x = int(r.integers(0, h - ch + 1)), int(r.integers(0, w - cw + 1))
        depth = [d[y : y + ch, x : x + cw] for d in depth]
        truth = [t[y : y + ch, x : x + cw] for t in truth]
        images = [i[y : y + ch, x : x + cw] for i in images]
        for k in K:
            k[0, 2] -= x
            k[1, 2] -= y
    return _batch(depth, truth, images, K, [x.T_rig_camera for x in v], full_width)


def _batch(
    depth: list[npt.NDArray[np.uint16]],
    truth: list[npt.NDArray[np.uint16]],
    images: list[npt.NDArray[np.uint8]],
    K: list[npt.NDArray[np.float64]],
    T: list[npt.NDArray[np.float64]],
    full_width: int | None = None,
) -> Batch:
    d = torch.from_numpy(np.stack(depth)[:, None].astype(np.float32) * np.float32(0.001))
    stacked = np.stack(images)  # (B, H, W) IR or (B, H, W, 3) colour
    chw = stacked[:, None] if stacked.ndim == 3 else stacked.transpose(0, 3, 1, 2)
    return Batch(
        depth=d,
        mask=(d > 0).float(),
        truth=torch.from_numpy(np.stack(truth)[:, None].astype(np.float32) * np.float32(0.001)),
        images=torch.from_numpy(np.ascontiguousarray(chw).astype(np.float32) / np.float32(255.0)),
        K=torch.from_numpy(np.stack(K).astype(np.float32)),
        T_rig_camera=torch.from_numpy(np.stack(T).astype(np.float32)),
        full_width=full_width,
    )
