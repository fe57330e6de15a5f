"""The default viewer layout: every camera's images, the fused clouds, the health plots."""

from __future__ import annotations

from collections.abc import Sequence, Set
from typing import Any

from capture_service.viewer import paths

__all__ = ["PLOTS", "rig_blueprint"]

# the plots of `<rig>/stats/<plot>/...`, in the order shown
PLOTS = {
    "fps": "frame rate (fps)",
    "sync_ms": "sync: offset from the set time, rig skew (ms)",
    "sets": "partial / dropped sets, frames missing",
    "latency_ms": "publish and denoise latency (ms)",
    "viewer": "viewer: sets logged / dropped",
}


def rig_blueprint(
    rig: str, cameras: Sequence[str], denoised: bool = True, color: Set[str] = frozenset()
) -> Any:
    """A grid of depth (raw, denoised), IR and colour (the cameras in `color`) per camera, 3D
    views of the clouds (coloured by the RGB camera where there is one), the plots."""
    import rerun.blueprint as rrb

    images = []
    for cam in cameras:
        images.append(
            rrb.Spatial2DView(
                origin=paths.image(rig, cam), contents=["$origin/depth/raw"], name=f"{cam} depth"
            )
        )
        if denoised:
            images.append(
                rrb.Spatial2DView(
                    origin=paths.image(rig, cam),
                    contents=["$origin/depth/denoised"],
                    name=f"{cam} denoised",
                )
            )
        images.append(
            rrb.Spatial2DView(
                origin=paths.image(rig, cam), contents=["$origin/ir"], name=f"{cam} IR"
            )
        )
        if cam in color:
            images.append(
                rrb.Spatial2DView(
                    origin=paths.camera(rig, cam),
                    contents=["$origin/color/image", "$origin/image/color"],
                    name=f"{cam} colour",
                )
            )

    def cloud_view(stage: str, name: str) -> Any:
        contents = [f"+ /{rig}/**", f"- /{rig}/stats/**"]
        for cam in cameras:
            # the depth images would be back-projected a second time under their pinhole
            contents += [f"- /{paths.image(rig, cam)}/depth/**", f"- /{paths.image(rig, cam)}/ir"]
            contents += [f"- /{paths.color(rig, cam)}", f"- /{paths.color(rig, cam, aligned=True)}"]
            other = "denoised" if stage == "raw" else "raw"
            contents.append(f"- /{paths.cloud(rig, cam, other)}")
        return rrb.Spatial3DView(origin=f"/{rig}", contents=contents, name=name)

    clouds = [cloud_view("raw", "fused raw clouds (rig frame)")]
    if denoised:
        clouds.append(cloud_view("denoised", "fused denoised clouds"))
    plots = [
        rrb.TimeSeriesView(origin=f"/{rig}/stats/{plot}", name=title)
        for plot, title in PLOTS.items()
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Grid(*images, grid_columns=(3 if denoised else 2) + bool(color), name="cameras"),
            rrb.Vertical(
                rrb.Horizontal(*clouds),
                rrb.Grid(*plots, grid_columns=3, name="health"),
                row_shares=[3, 2],
            ),
            column_shares=[2, 3],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        # follow the newest data: this is a live view
        rrb.TimePanel(timeline=paths.TIME_CAPTURE, state="collapsed", play_state="following"),
    )
