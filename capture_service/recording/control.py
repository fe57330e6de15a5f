"""Remote recording control: what `@control/record/start` accepts, and where it may record.

A request comes from anyone who can reach the service's Zenoh endpoint, so it is checked in
full before anything happens: size, JSON, known keys, types, and a folder inside one of the
allowed roots (`recorder.allowed_roots`; by default the recorder's own directory), with `..`
and symbolic links resolved first so that no request escapes a root.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capture_service.errors import UserError

__all__ = ["MAX_REQUEST_BYTES", "ControlError", "StartRequest", "parse_start", "resolve_folder"]

MAX_REQUEST_BYTES = 16 * 1024
_KEYS = {"path": str, "duration_s": float, "every": int, "max_gb": float}
_KINDS = {str: "a string", float: "a number", int: "a whole number"}


class ControlError(UserError):
    """A refused control request; the message goes back to the caller as `error`."""


@dataclass(frozen=True)
class StartRequest:
    path: str
    duration_s: float | None = None
    every: int | None = None
    max_gb: float | None = None


def parse_start(payload: bytes) -> StartRequest:
    """A start request from its JSON payload, or ControlError saying what is wrong with it."""
    if len(payload) > MAX_REQUEST_BYTES:
        raise ControlError(f"request of {len(payload)} bytes; at most {MAX_REQUEST_BYTES}")
    try:
        doc = json.loads(payload.decode("utf-8")) if payload else None
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise ControlError('the request is not JSON; send {"path": "FOLDER"}') from None
    if not isinstance(doc, dict):
        raise ControlError('the request must be a JSON object such as {"path": "FOLDER"}')
    unknown = sorted(set(doc) - set(_KEYS))
    if unknown:
        raise ControlError(f"unknown key {unknown[0]!r}; allowed: {', '.join(_KEYS)}")
    values: dict[str, Any] = {}
    for key, kind in _KEYS.items():
        value = doc.get(key)
        if value is None:
            continue
        ok = isinstance(value, kind) or (kind is float and isinstance(value, int))
        if isinstance(value, bool) or not ok:
            raise ControlError(f"{key} must be {_KINDS[kind]}, got {value!r}")
        if kind is not str and (not math.isfinite(value) or value <= 0):
            raise ControlError(f"{key} must be positive, got {value!r}")
        values[key] = value
    if not values.get("path"):
        raise ControlError('the request needs "path": the folder to record into')
    return StartRequest(**values)


def resolve_folder(path: str, roots: list[Path]) -> Path:
    """The folder a request names: relative paths inside the first root; any path must lie
    inside one of `roots` once resolved."""
    if "\x00" in path:
        raise ControlError("the path holds a NUL character")
    resolved_roots = [r.expanduser().resolve() for r in roots]
    candidate = Path(path).expanduser()
    if not candidate.is_absolute():
        candidate = resolved_roots[0] / candidate
    folder = candidate.resolve()
    for root in resolved_roots:
        if folder == root or folder.is_relative_to(root):
            return folder
    allowed = ", ".join(str(r) for r in resolved_roots)
    raise ControlError(
        f"{path} is outside the folders this service records into ({allowed}); record there, "
        "or add the folder to recorder.allowed_roots"
    )
