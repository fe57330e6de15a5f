"""Loading pyrealsense2 without making it a hard requirement of `import capture_service`.

pyrealsense2 links against libusb-1.0, which a minimal Linux install lacks. The `libusb-package`
wheel ships that library; loading it into the global symbol namespace before the import lets
pyrealsense2 resolve it without a system package. A system libusb, where present, works as well.
"""

from __future__ import annotations

import ctypes
import importlib
import logging
from types import ModuleType

from capture_service.errors import UserError

__all__ = ["RealSenseUnavailable", "load_sdk", "sdk_version"]

log = logging.getLogger(__name__)


class RealSenseUnavailable(UserError):
    """pyrealsense2 cannot be loaded on this machine; the message says why and what to do."""


_sdk: ModuleType | None = None
_failure: str | None = None


def _preload_libusb() -> None:
    try:
        import libusb_package
    except ImportError:
        return  # rely on a system libusb-1.0
    path = libusb_package.get_library_path()
    if path is not None:
        try:
            ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
        except OSError as exc:
            log.debug("could not preload %s: %s", path, exc)


def load_sdk() -> ModuleType:
    """The pyrealsense2 module, or RealSenseUnavailable with the reason and the fix."""
    global _sdk, _failure
    if _sdk is not None:
        return _sdk
    if _failure is None:
        _preload_libusb()
        try:
            _sdk = importlib.import_module("pyrealsense2")
            return _sdk
        except ImportError as exc:
            reason = str(exc)
            if "libusb" in reason:
                fix = (
                    "install libusb: `pip install libusb-package` or `apt-get install libusb-1.0-0`"
                )
            elif "No module named" in reason:
                fix = "install it: `pip install pyrealsense2` (x86-64 Linux/Windows wheels on PyPI)"
            else:
                fix = "reinstall it for this Python: `pip install --force-reinstall pyrealsense2`"
            _failure = f"the RealSense SDK (pyrealsense2) cannot be loaded: {reason}; {fix}"
    raise RealSenseUnavailable(_failure)


def sdk_version() -> str | None:
    """pyrealsense2's version, or None when it cannot be loaded."""
    try:
        rs = load_sdk()
    except RealSenseUnavailable:
        return None
    return str(getattr(rs, "__version__", "unknown"))
