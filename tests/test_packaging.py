"""A plain (non-editable) install: the wheel carries every package, the shipped model and the
built-in rig, and the service runs from it in an empty directory."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from conftest import endpoint, free_port

from capture_service.denoise import SHIPPED_MODEL

ROOT = Path(__file__).resolve().parents[1]


MAPPED = {"capture_service.models", "capture_service.rigs"}  # data folders, no __init__.py


def _listed_packages() -> list[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    return sorted(config["packages"])


def test_every_package_of_the_tree_is_in_the_wheels_list():
    # the list is by hand (two are mapped, from models/ and calibration/): a new package must
    # be on it
    tree = sorted(
        ".".join(p.parent.relative_to(ROOT).parts)
        for p in (ROOT / "capture_service").rglob("__init__.py")
    )
    assert sorted(set(_listed_packages()) - MAPPED) == tree


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # from a copy of the tree: setuptools builds in ./build, and a stale one there would both
    # change the source tree and carry deleted files into the wheel
    source = tmp_path_factory.mktemp("source") / "tree"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "dist", "runs", "*.egg-info", "__pycache__", ".*_cache",
    ))  # fmt: skip
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
         "--wheel-dir", str(out), str(source)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    (built,) = out.glob("capture_service-*.whl")
    return built


def test_the_wheel_carries_the_shipped_model_its_card_and_the_rig(wheel: Path):
    names = set(zipfile.ZipFile(wheel).namelist())
    for model in (ROOT / "models").iterdir():
        assert f"capture_service/models/{model.name}" in names
    for rig in (ROOT / "calibration").glob("*.yaml"):
        assert f"capture_service/rigs/{rig.name}" in names
    for package in _listed_packages():
        if package not in MAPPED:
            assert package.replace(".", "/") + "/__init__.py" in names


def test_the_service_runs_from_a_wheel_install_in_an_empty_directory(wheel: Path, tmp_path: Path):
    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
         "--target", str(site), str(wheel)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    empty = tmp_path / "elsewhere"
    empty.mkdir()
    # the scratch install comes first on the path; the dependencies come from this venv
    env = dict(os.environ, PYTHONPATH=str(site), PYTHONUNBUFFERED="1")
    where = subprocess.run(
        [sys.executable, "-c",
         "import capture_service.denoise as d, capture_service.calibration as c; "
         "print(d.__file__, d.SHIPPED_MODEL, c.BUILTIN_RIG)"],
        cwd=empty, env=env, check=True, capture_output=True, text=True, timeout=60,
    ).stdout.split()  # fmt: skip
    assert all(Path(p).is_relative_to(site) for p in where), where
    assert Path(where[1]).is_file() and Path(where[2]).is_file()

    result = subprocess.run(
        [sys.executable, "-m", "capture_service", "run", "--duration", "3",
         "--listen", endpoint(free_port())],
        cwd=empty, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-3000:]
    assert f"denoiser {SHIPPED_MODEL.stem}@" in output and "no denoising" not in output
    assert "rig mock, 4 cameras" in output
    assert "Traceback" not in output
    assert not any(empty.iterdir())  # nothing written where it ran
