"""device_repository.json is read as the paper's loader reads it, by every caller.

`paper_intrinsics` is written from the loader's behaviour (VCL3D/DeepDepthDenoising,
`importers/intrinsics.py`): each device's `["Depth Intrinsics"][0]["1280x720"]` as a 3x3
matrix, fx, cx, fy and cy divided by the decimation scale.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import data_file

from capture_service.denoise.benchmark import read_real_frame
from capture_service.denoise.quality import d415_intrinsics
from capture_service.errors import UserError
from capture_service.frames import Intrinsics
from capture_service.recording.device_repository import (
    RepositoryError,
    parse_repository,
    read_repository,
    repository_intrinsics,
    repository_matrix,
)

REPOSITORY = "d415_real/device_repository.json"


def paper_intrinsics(path: Path, device: str, scale: float) -> np.ndarray:
    by_device = {
        d["Device"]: d["Depth Intrinsics"][0]["1280x720"] for d in json.loads(path.read_text())
    }
    K = np.array(by_device[device], dtype=np.float64).reshape(3, 3)
    K[0, 0] /= scale
    K[0, 2] /= scale
    K[1, 1] /= scale
    K[1, 2] /= scale
    return K


def test_every_device_gets_the_loaders_intrinsics_at_each_decimation():
    path = data_file(REPOSITORY)
    repository = read_repository(path)
    assert len(repository) == 11
    for device in repository:
        for scale in (1, 2, 4):
            w, h = 1280 // scale, 720 // scale
            k = repository_intrinsics(repository, device, w, h)
            assert (k.width, k.height) == (w, h)
            assert np.allclose(k.matrix(), paper_intrinsics(path, device, scale), rtol=0, atol=1e-9)
    # the M11 frame's, in numbers: plain halving, a quarter pixel from pixel-centre scaling
    k = repository_intrinsics(repository, "M11", 640, 360)
    assert k.fx == pytest.approx(963.8802490234375 / 2)
    assert k.cx == pytest.approx(630.327880859375 / 2)
    factory = Intrinsics(1280, 720, k.fx * 2, k.fy * 2, k.cx * 2, k.cy * 2)
    assert factory.scaled(640, 360).cx - k.cx == pytest.approx(-0.25)


def test_the_callers_agree_the_real_frame_and_the_quality_toolkit():
    path = data_file(REPOSITORY)
    expected = paper_intrinsics(path, "M11", 2)
    depth, k = read_real_frame(data_file("d415_real/0_M11_depth_0.png"))
    assert depth.shape == (360, 640)
    assert np.allclose(k.matrix(), expected, rtol=0, atol=1e-9)
    for doc in (path.read_text(), json.loads(path.read_text())):
        assert np.allclose(d415_intrinsics(doc, "M11", 640, 360).matrix(), expected, atol=1e-9)
    with pytest.raises(KeyError, match="'nope' is not in the repository"):
        d415_intrinsics(path.read_text(), "nope", 640, 360)


def test_the_matrix_written_for_an_image_reads_back_as_its_intrinsics():
    k = Intrinsics(640, 360, 481.5, 480.25, 315.125, 178.375)
    repository = {"cam0": repository_matrix(k)}
    assert repository["cam0"][:3] == [963.0, 0.0, 630.25]  # what the loader halves
    back = repository_intrinsics(repository, "cam0", 640, 360)
    assert (back.fx, back.fy, back.cx, back.cy) == (k.fx, k.fy, k.cx, k.cy)


def test_a_file_the_loader_could_not_read_is_named(tmp_path: Path):
    bad = tmp_path / "device_repository.json"
    bad.write_text(json.dumps([{"Device": "cam0", "Depth Intrinsics": [{"640x480": [1] * 9}]}]))
    with pytest.raises(RepositoryError, match=r'device_repository\.json: not a device repository \(a list of objects with "Device" and "Depth Intrinsics": \[\{"1280x720": \[9 numbers\]\}\]'):  # fmt: skip
        read_repository(bad)
    bad.write_text("[{")
    with pytest.raises(RepositoryError, match=r"device_repository\.json: cannot be read as JSON"):
        read_repository(bad)
    with pytest.raises(RepositoryError, match=r"repo: not a device repository .*not a list"):
        parse_repository({"Device": "cam0"}, "repo")
    assert issubclass(RepositoryError, UserError)  # one message, exit 2 in the CLI


def test_a_real_frame_of_a_4_3_mode_is_refused(tmp_path: Path):
    import cv2

    frame = tmp_path / "0_M11_depth_0.png"
    cv2.imwrite(str(frame), np.ones((480, 640), np.uint16))
    (tmp_path / "device_repository.json").write_bytes(data_file(REPOSITORY).read_bytes())
    with pytest.raises(UserError, match=r"640x480, where a D415 frame of a 16:9 mode is needed"):
        read_real_frame(frame)
    frame.rename(tmp_path / "0_M99_depth_0.png")
    cv2.imwrite(str(tmp_path / "0_M99_depth_0.png"), np.ones((360, 640), np.uint16))
    with pytest.raises(UserError, match=r"device 'M99' is not in .*device_repository\.json"):
        read_real_frame(tmp_path / "0_M99_depth_0.png")
