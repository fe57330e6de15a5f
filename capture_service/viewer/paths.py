"""Entity paths and timelines of the Rerun recording (docs/viewer.md lists them)."""

from __future__ import annotations

__all__ = [
    "STAGES",
    "TIME_CAPTURE",
    "TIME_SET",
    "camera",
    "cloud",
    "color",
    "color_camera",
    "depth",
    "image",
    "ir",
    "stat",
]

TIME_CAPTURE = "capture_time"  # the set's rig-aligned capture time (t_sync_ns)
TIME_SET = "set"  # the sync set id

STAGES = ("raw", "denoised")


def camera(rig: str, cam: str) -> str:
    """The camera's frame: Transform3D camera-to-rig (static)."""
    return f"{rig}/{cam}"


def image(rig: str, cam: str) -> str:
    """The image plane: Pinhole (static); depth/raw, depth/denoised and ir below it."""
    return f"{rig}/{cam}/image"


def depth(rig: str, cam: str, stage: str) -> str:
    return f"{rig}/{cam}/image/depth/{stage}"


def ir(rig: str, cam: str) -> str:
    return f"{rig}/{cam}/image/ir"


def color_camera(rig: str, cam: str) -> str:
    """The RGB camera's frame: Transform3D colour-to-depth camera (static)."""
    return f"{rig}/{cam}/color"


def color(rig: str, cam: str, aligned: bool = False) -> str:
    """The RGB camera's image: under its own Pinhole, or under the depth's when registered."""
    return f"{rig}/{cam}/image/color" if aligned else f"{rig}/{cam}/color/image"


def cloud(rig: str, cam: str, stage: str) -> str:
    """Points3D in the camera's frame, placed in the rig frame by the camera's transform."""
    return f"{rig}/{cam}/cloud/{stage}"


def stat(rig: str, plot: str, series: str) -> str:
    return f"{rig}/stats/{plot}/{series}"
