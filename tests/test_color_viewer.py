"""Colour in Rerun: the RGB camera's image under its own pinhole and pose, a registered one
under the depth's, the left imager's colour as the IR image, and clouds coloured by it; read
back from a real .rrd file with Rerun's own reader."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import endpoint, free_port, images_by_set
from test_viewer import read_rrd

from capture_service.client import CaptureClient
from capture_service.config import parse_config
from capture_service.service import CaptureService
from capture_service.viewer.sink import parse_spec

pytestmark = pytest.mark.slow

CONFIG = """
cameras:
  - {name: cam0, serial: MOCK00000000, sync_role: master, color: {rgb: true}}
  - {name: cam1, serial: MOCK00000001, sync_role: slave, color: {rgb: true, align: true}}
  - {name: cam2, serial: MOCK00000002, sync_role: slave, color: {ir_rgb: true}}
denoiser: {enabled: false}
viewer: {every_nth: 3}
"""


def image_of(rb, i: int) -> np.ndarray:
    fmt = rb.column("Image:format")[i].values[0].as_py()
    raw = rb.column("Image:buffer")[i].values[0].values.to_numpy(zero_copy_only=False)
    channels = len(raw) // (fmt["width"] * fmt["height"])
    return np.asarray(raw).reshape(fmt["height"], fmt["width"], channels).squeeze()


def test_rerun_shows_the_colour_and_colours_the_clouds(tmp_path):
    path = tmp_path / "run.rrd"
    port = free_port()
    service = CaptureService(parse_config(CONFIG), listen=[endpoint(port)], rerun=parse_spec(f"save={path}"))  # fmt: skip
    service.start()
    try:
        with CaptureClient(connect=[endpoint(port)]) as client:
            received = images_by_set(client, "capture/mock/cam0/color")
    finally:
        service.close()
    assert service.viewer_status is not None and service.viewer_status["errors"] == 0

    rrd = read_rrd(path)
    # the RGB camera: its own frame beside the left imager and its own lens
    assert {"Transform3D:translation", "Transform3D:mat3x3"} <= rrd["/mock/cam0/color"]["static"]
    assert "Pinhole:image_from_camera" in rrd["/mock/cam0/color/image"]["static"]
    logged = {s: (rb, i) for s, rb, i in rrd["/mock/cam0/color/image"]["rows"]}
    common = sorted(set(logged) & set(received))
    assert len(common) >= 5
    for set_id in common[:3]:
        rb, i = logged[set_id]
        np.testing.assert_array_equal(image_of(rb, i), received[set_id])
    # registered to depth: under the depth's pinhole, at its size
    rb, i = rrd["/mock/cam1/image/color"]["rows"][0][1:]
    assert image_of(rb, i).shape == (360, 640, 3)
    # the left imager's colour is the IR image, in colour
    rb, i = rrd["/mock/cam2/image/ir"]["rows"][0][1:]
    assert image_of(rb, i).shape == (360, 640, 3)
    assert "/mock/cam2/color/image" not in rrd
    # the clouds are coloured: not grey
    for cam in ("cam0", "cam1", "cam2"):
        rb, i = rrd[f"/mock/{cam}/cloud/raw"]["rows"][-1][1:]
        colors = np.asarray(rb.column("Points3D:colors")[i].values.to_numpy(zero_copy_only=False))
        rgba = colors.astype(np.uint32).view(np.uint8).reshape(-1, 4)  # packed 0xRRGGBBAA
        assert np.abs(rgba[:, 3].astype(int) - rgba[:, 1]).mean() > 3, cam
