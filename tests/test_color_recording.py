"""Colour in recordings: the recorder stores the RGB camera's images and the left imager's
colour losslessly in either format, record info names them, replay gives back the same
pixels and timing, the dataset reads them, and export-ddd writes the real colour."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.color import DepthToColor
from capture_service.config import parse_config
from capture_service.recording.dataset import MultiViewDataset
from capture_service.recording.export_ddd import export_ddd
from capture_service.recording.format import RecordingReader
from capture_service.service import CaptureService
from capture_service.sources.mock.rig import MockRig
from capture_service.sources.replay import replay_config

pytestmark = pytest.mark.slow

# cam0: the RGB camera as taken, at 1280x720; cam1: the left imager in colour and the RGB
# camera registered to depth
CONFIG = """
cameras:
  - {name: cam0, serial: MOCK00000000, sync_role: master, color: {rgb: true, width: 1280, height: 720}}
  - {name: cam1, serial: MOCK00000001, sync_role: slave, color: {rgb: true, align: true, ir_rgb: true}}
denoiser: {enabled: false}
"""


def _record(folder: Path, codec: str, sets: int = 12) -> None:
    config = parse_config(CONFIG)
    config.recorder.enabled, config.recorder.directory = True, folder
    config.recorder.codec = codec  # type: ignore[assignment]
    with CaptureService(config, listen=[endpoint(free_port())]) as service:
        assert wait_until(
            lambda: service.status().to_wire()["recorder"].get("sets_written", 0) >= sets, 90
        )


@pytest.fixture(scope="module", params=["zstd", "png"])
def recording(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp(f"colour-{request.param}") / "rec"
    _record(folder, request.param)
    return folder


def test_colour_is_recorded_losslessly_and_named_by_record_info(recording: Path):
    reader = RecordingReader(recording)
    info = reader.info()
    assert info["color"] == ["cam0", "cam1"] and info["ir_rgb"] == ["cam1"]
    rig = MockRig(parse_config(CONFIG))
    sets = list(reader.sets())
    # a depth frame goes without colour only where no RGB frame was near (the very first)
    coloured = [s for s in sets if len(s.load_color()) == 2]
    assert len(coloured) >= len(sets) - 1
    checked = 0
    for s in coloured[:4]:
        images, colors = s.load(), s.load_color()
        assert colors["cam0"].shape == (720, 1280, 3) and colors["cam1"].shape == (360, 640, 3)
        for i, cam in enumerate(["cam0", "cam1"]):
            shot = rig.cameras[i].capture(s.cameras[cam]["frame"])
            meta = s.color_meta(cam)
            assert shot.color is not None and meta is not None and meta["frame"] == shot.color.k
            assert np.array_equal(colors[cam], shot.color.image), (cam, s.set_id)
            assert np.array_equal(images[cam][1], shot.ir)  # cam1: (360, 640, 3)
            checked += 1
    assert checked == 8


def test_replay_gives_back_the_same_colour_and_its_timing(recording: Path, tmp_path: Path):
    again = tmp_path / "again"
    config = replay_config(recording, speed=0)
    assert config.cameras[1].color.align and config.cameras[1].color.ir_rgb
    config.denoiser.enabled = False
    config.recorder.enabled, config.recorder.directory = True, again
    service = CaptureService(config, listen=[endpoint(free_port())])
    service.start()
    try:
        assert wait_until(lambda: all(r.state == "finished" for r in service.readers), 90)
        status = service.status().to_wire()
    finally:
        service.close()
    original = {s.set_id: s for s in RecordingReader(recording).sets()}
    # the very first set may have gone without colour (no RGB frame near it yet)
    recorded_colour = sum("cam0" in s.load_color() for s in original.values())
    assert recorded_colour >= len(original) - 1 >= 11
    assert status["cameras"]["cam0"]["color"]["published"] == recorded_colour
    replayed = list(RecordingReader(again).sets())
    assert sorted(s.set_id for s in replayed) == sorted(original)
    for s in replayed:
        first = original[s.set_id]
        colors, colors0 = s.load_color(), first.load_color()
        assert sorted(colors) == sorted(colors0)
        for cam in colors:
            assert np.array_equal(colors[cam], colors0[cam])
            assert s.color_meta(cam) == first.color_meta(cam)
            assert np.array_equal(s.load()[cam][1], first.load()[cam][1])
    session = RecordingReader(again).session["cameras"]
    assert session["cam0"]["color"]["width"] == 1280 and session["cam1"]["ir_format"] == "rgb8"


def test_the_dataset_and_export_ddd_carry_the_real_colour(recording: Path, tmp_path: Path):
    dataset = MultiViewDataset(recording)
    reader = RecordingReader(recording)
    index = next(i for i, (_, s) in enumerate(dataset._source.entries) if len(s.load_color()) == 2)  # type: ignore[union-attr]
    first = dataset._source.entries[index][1]  # type: ignore[union-attr]
    images = first.load()
    ws = dataset[index]
    # training's IR stays one channel: the left imager's colour as its luminance
    cam1 = next(v for v in ws.views if v.camera == "cam1")
    assert cam1.ir.ndim == 2
    assert np.array_equal(cam1.ir, cv2.cvtColor(images["cam1"][1], cv2.COLOR_RGB2GRAY))
    colours = dataset._source.load_color(index)  # type: ignore[union-attr]
    assert np.array_equal(colours["cam1"], images["cam1"][1])  # the left imager's own colour
    # cam0's RGB camera, registered to its depth with its own lens and extrinsics
    info = reader.session["cameras"]["cam0"]
    cam0 = next(v for v in ws.views if v.camera == "cam0")
    from capture_service.sources.replay import color_info_from_json

    ci = color_info_from_json(info["color"])
    assert ci is not None
    expected = DepthToColor(cam0.intrinsics, ci.intrinsics, ci.T_color_depth).align(
        images["cam0"][0], 0.001, first.load_color()["cam0"]
    )
    assert np.array_equal(colours["cam0"], expected) and colours["cam0"].shape == (360, 640, 3)

    summary = export_ddd(recording, tmp_path / "ddd")
    data = tmp_path / "ddd" / recording.name / "Data"
    assert summary.sets_written >= 12
    set_name = f"{dataset._source.entries[index][0]:08d}"  # type: ignore[union-attr]
    pngs = sorted(data.glob(f"{set_name}_*_color_.png"))
    written = {p.name.split("_")[1]: cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in pngs}
    devices = sorted(written)
    by_device = dict(zip(devices, ["cam0", "cam1"], strict=True))
    for device, bgr in written.items():
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        assert np.array_equal(rgb, colours[by_device[device]])
        assert np.abs(rgb[..., 0].astype(int) - rgb[..., 2]).mean() > 2  # not grey
    # and the export reads back with the same luminance as its IR
    back = MultiViewDataset(tmp_path / "ddd")
    view = next(v for v in back[index].views if v.camera == "cam1")
    assert np.array_equal(view.ir, cam1.ir)


def test_self_supervised_training_takes_the_recorded_colour_for_its_photometric_term(recording: Path, tmp_path: Path):  # fmt: skip
    torch = pytest.importorskip("torch")
    from capture_service.training.data import world_batch
    from capture_service.training.trainer import TrainSettings, train

    dataset = MultiViewDataset(recording)
    i = next(i for i in range(len(dataset)) if dataset.with_color(i)[1] is not None)
    world, colours = dataset.with_color(i)
    assert colours is not None and [v.camera for v in world.views] == dataset.cameras
    assert np.array_equal(colours[1], dataset._source.load_color(i)["cam1"])  # type: ignore[union-attr]
    batch = world_batch(world, None, None, colours)
    assert batch.images.shape == (2, 3, 360, 640)
    assert torch.equal(batch.images[0].permute(1, 2, 0), torch.from_numpy(colours[0]).float() / 255)
    assert world_batch(dataset[i]).images.shape == (2, 1, 360, 640)  # IR without colour
    settings = TrainSettings(mode="self-supervised", steps=1, threads=1, ndf=4, bf16=False,
                             validate_every=1, validation_crop=(48, 64), checkpoint_every_s=1e9,
                             ssl_crop=(64, 96), data=str(recording))  # fmt: skip
    history = train(tmp_path / "colour.pt", settings)
    assert history["runs"][-1]["photometric_images"] == "colour registered to depth"
