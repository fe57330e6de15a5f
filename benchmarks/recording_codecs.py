"""Recorder image codecs: encode and decode cost per image, one thread, on real mock frames.

What the recorder spends its CPU on is encoding each set's images (4 cameras x depth z16 +
IR y8, and the mock's clean depth). This renders `--sets` sets of the built-in mock rig
(`MockCamera.capture`, the service's own frames, the scene moving between them) and the real
D415 frame of tests/data, then times each lossless candidate on one thread, image by image:
median and p90 encode and decode time, and the encoded size against the raw pixels. Every
candidate is checked to give back the very pixels.

    python benchmarks/recording_codecs.py --sets 16 --out benchmarks/results/recording_codecs.json
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

if sys.version_info >= (3, 14):
    from compression import zstd
else:
    from backports import zstd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import write_report

from capture_service.config import default_mock_config
from capture_service.recording.format import PNG_PARAMS, decode_npy_zst, encode_image
from capture_service.sources.mock.rig import MockRig

REAL_FRAME = Path(__file__).resolve().parents[1] / "tests/data/d415_real/0_M11_depth_0.png"

Encode = Callable[[np.ndarray], bytes]
Decode = Callable[[bytes, np.ndarray], np.ndarray]


def _png(params: list[int]) -> tuple[Encode, Decode]:
    def enc(img: np.ndarray) -> bytes:
        ok, buf = cv2.imencode(".png", img, params)
        assert ok
        return buf.tobytes()

    def dec(data: bytes, like: np.ndarray) -> np.ndarray:
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)

    return enc, dec


def _raw(compress: Callable[[Any], bytes], decompress: Callable[[bytes], bytes]) -> tuple[Encode, Decode]:  # fmt: skip
    """A byte codec on the raw little-endian pixels (C order), as the recorder would write them."""

    def enc(img: np.ndarray) -> bytes:
        return compress(memoryview(np.ascontiguousarray(img, img.dtype.newbyteorder("<"))).cast("B"))  # fmt: skip

    def dec(data: bytes, like: np.ndarray) -> np.ndarray:
        dt = like.dtype.newbyteorder("<")
        return np.frombuffer(decompress(data), dt).reshape(like.shape)

    return enc, dec


def _planes(compress: Callable[[Any], bytes], decompress: Callable[[bytes], bytes]) -> tuple[Encode, Decode]:  # fmt: skip
    """The same, with a 16-bit image's low and high bytes as two planes (a byte shuffle)."""

    def enc(img: np.ndarray) -> bytes:
        if img.dtype.itemsize == 1:
            return compress(img.tobytes())
        b = img.astype("<u2").view(np.uint8).reshape(-1, 2)
        return compress(np.ascontiguousarray(b.T).tobytes())

    def dec(data: bytes, like: np.ndarray) -> np.ndarray:
        raw = np.frombuffer(decompress(data), np.uint8)
        if like.dtype.itemsize == 1:
            return raw.reshape(like.shape)
        return np.ascontiguousarray(raw.reshape(2, -1).T).view("<u2").reshape(like.shape)

    return enc, dec


def _v2_decode(data: bytes, like: np.ndarray) -> np.ndarray:
    return decode_npy_zst(data)


def candidates() -> dict[str, tuple[Encode, Decode]]:
    """Each candidate by name; zstandard and lz4 only where installed (not dependencies)."""
    out = {
        "png (recorder v1: level 1, RLE, SUB)": _png(PNG_PARAMS),
        "png level 0 (stored)": _png([cv2.IMWRITE_PNG_COMPRESSION, 0]),
        "png level 1 (default strategy)": _png([cv2.IMWRITE_PNG_COMPRESSION, 1]),
        "recorder v2: zstd 1 of NPY (compression.zstd)": (encode_image, _v2_decode),
    }
    for level in (1, 2, 3):
        out[f"zstd {level} (compression.zstd)"] = _raw(lambda b, lv=level: zstd.compress(b, lv), zstd.decompress)  # fmt: skip
    out["zstd 1, byte planes (compression.zstd)"] = _planes(lambda b: zstd.compress(b, 1), zstd.decompress)  # fmt: skip
    try:
        import zstandard
    except ImportError:
        pass
    else:
        c, d = zstandard.ZstdCompressor(level=1), zstandard.ZstdDecompressor()
        out["zstd 1 (zstandard)"] = _raw(c.compress, d.decompress)
    try:
        import lz4.frame
    except ImportError:
        pass
    else:
        out["lz4 frame (lz4)"] = _raw(lz4.frame.compress, lz4.frame.decompress)
    return out


def mock_images(n_sets: int, step: int) -> dict[str, list[np.ndarray]]:
    rig = MockRig(default_mock_config())
    images: dict[str, list[np.ndarray]] = {"depth z16": [], "ir y8": [], "truth z16": []}
    for k in range(n_sets):
        for cam in rig.cameras:
            shot = cam.capture(1 + k * step)  # 1 + k*step: the scene moves between sets
            images["depth z16"].append(shot.depth)
            images["ir y8"].append(shot.ir)
            images["truth z16"].append(shot.truth)
    return images


def measure(enc: Encode, dec: Decode, imgs: list[np.ndarray], repeat: int) -> dict[str, float]:
    t_enc, t_dec, sizes = [], [], []
    for img in imgs:
        for _ in range(repeat):
            t = time.perf_counter()
            data = enc(img)
            t_enc.append(time.perf_counter() - t)
            t = time.perf_counter()
            back = dec(data, img)
            t_dec.append(time.perf_counter() - t)
        if not np.array_equal(back, img):
            raise AssertionError("not lossless")
        sizes.append(len(data) / img.nbytes)
    return {
        "encode_ms_p50": round(1000 * float(np.median(t_enc)), 3),
        "encode_ms_p90": round(1000 * float(np.percentile(t_enc, 90)), 3),
        "decode_ms_p50": round(1000 * float(np.median(t_dec)), 3),
        "size_of_raw": round(float(np.median(sizes)), 3),
        "images": len(imgs) * repeat,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=16, help="mock sets (4 images of each kind)")
    parser.add_argument("--step", type=int, default=15, help="frames between rendered sets")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    images = mock_images(args.sets, args.step)
    real = cv2.imread(str(REAL_FRAME), cv2.IMREAD_UNCHANGED)
    if real is not None:
        images["real D415 depth z16 (x50)"] = [real]
    results: dict[str, Any] = {}
    for kind, imgs in images.items():
        repeat = 50 if len(imgs) == 1 else 1
        h, w = imgs[0].shape
        results[kind] = {"size": f"{w}x{h}", "codecs": {}}
        for name, (enc, dec) in candidates().items():
            results[kind]["codecs"][name] = row = measure(enc, dec, imgs, repeat)
            print(f"{kind:28s} {name:48s} {row}", flush=True)
    per_set = {}
    for name in results["depth z16"]["codecs"]:
        ms = {k: results[k]["codecs"][name]["encode_ms_p50"] for k in ("depth z16", "ir y8", "truth z16")}  # fmt: skip
        plain = 4 * (ms["depth z16"] + ms["ir y8"])
        per_set[name] = {
            "encode_ms_per_set": round(plain, 2),
            "cores_at_30_sets_s": round(plain * 30 / 1000, 2),
            "encode_ms_per_set_with_truth": round(plain + 4 * ms["truth z16"], 2),
            "cores_at_30_sets_s_with_truth": round((plain + 4 * ms["truth z16"]) * 30 / 1000, 2),
        }
        print(f"{'per set (4 cameras)':28s} {name:48s} {per_set[name]}", flush=True)
    report = {
        "benchmark": "recording_codecs",
        "date": time.strftime("%Y-%m-%d"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "load_average_at_end": os.getloadavg(),
        "python": platform.python_version(),
        "opencv": cv2.__version__,
        "results": results,
        "per_set": per_set,
    }
    write_report(report, args.out)


if __name__ == "__main__":
    main()
