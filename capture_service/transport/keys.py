"""The Zenoh key scheme of the public contract (v1)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DEFAULT_PREFIX", "Keys", "denoiser_alive"]

DEFAULT_PREFIX = "capture"


@dataclass(frozen=True)
class Keys:
    prefix: str
    rig: str

    def depth(self, camera: str, stage: str) -> str:
        """stage: raw, denoised or truth."""
        return f"{self.prefix}/{self.rig}/{camera}/depth/{stage}"

    def ir(self, camera: str) -> str:
        return f"{self.prefix}/{self.rig}/{camera}/ir"

    def color(self, camera: str) -> str:
        """The RGB camera's images (rgb8)."""
        return f"{self.prefix}/{self.rig}/{camera}/color"

    def info(self, camera: str) -> str:
        return f"{self.prefix}/{self.rig}/{camera}/info"

    @property
    def frameset(self) -> str:
        return f"{self.prefix}/{self.rig}/frameset"

    @property
    def status(self) -> str:
        return f"{self.prefix}/{self.rig}/status"

    def control(self, name: str) -> str:
        return f"{self.prefix}/{self.rig}/@control/{name}"

    @property
    def alive(self) -> str:
        """Liveliness token of a running service."""
        return f"{self.prefix}/{self.rig}/@alive"

    def camera_alive(self, camera: str) -> str:
        """Liveliness token of a camera while it streams."""
        return f"{self.prefix}/{self.rig}/{camera}/@alive"


def denoiser_alive(prefix: str, worker: str) -> str:
    """Liveliness token of a stand-alone denoise worker (`worker`: its Zenoh session id)."""
    return f"{prefix}/@denoise/{worker}"
