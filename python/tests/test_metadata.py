"""ImageJ and OME-TIFF z-stacks: the plane step gives SWING and the pixel
size `um_per_px`, in the package and in `allfocus stack`."""

import json

import numpy as np
import pytest

import allfocus

tifffile = pytest.importorskip("tifffile")


@pytest.fixture(scope="module")
def frames():
    return allfocus.simulate("surface", 4, frame=1, width=64, height=64)[0]


def write_imagej(path, frames):
    # 4 px per µm: 0.25 µm per pixel; 2.5 µm between planes.
    tifffile.imwrite(path, frames, imagej=True, resolution=(4.0, 4.0),
                     metadata={"spacing": 2.5, "unit": "um", "axes": "ZYX"})


def write_ome(path, frames):
    tifffile.imwrite(path, frames, ome=True, metadata={
        "axes": "ZYX", "PhysicalSizeZ": 500, "PhysicalSizeZUnit": "nm",
        "PhysicalSizeX": 0.0002, "PhysicalSizeXUnit": "mm",
        "PhysicalSizeY": 0.0002, "PhysicalSizeYUnit": "mm"})


@pytest.mark.parametrize("kind,plane_um,um_per_px", [("imagej", 2.5, 0.25),
                                                     ("ome", 0.5, 0.2)])
def test_metadata_gives_swing_and_pixel_size(kind, plane_um, um_per_px, frames, cli,
                                             tmp_path):
    path = tmp_path / f"{kind}.tif"
    (write_imagej if kind == "imagej" else write_ome)(path, frames)
    r = allfocus.stack(path, backend="cpu")
    assert r.metadata["plane_um"] == pytest.approx(plane_um)
    assert r.metadata["um_per_px"] == pytest.approx(um_per_px)
    assert r.summary["parameters"]["swing_um"] == pytest.approx(plane_um * 30, rel=1e-6)
    assert r.summary["parameters"]["plane_um"] == pytest.approx(plane_um, rel=1e-6)
    # The command takes the same SWING from the file.
    cli("stack", path, "--out", tmp_path / "cli", "--backend", "cpu")
    s = json.loads((tmp_path / "cli" / "summary.json").read_text())
    assert s["parameters"]["swing_um"] == r.summary["parameters"]["swing_um"]
    assert allfocus.locate(r)["um_per_px"] == pytest.approx(um_per_px)
    # A SWING given wins.
    assert allfocus.stack(path, swing_um=7).summary["parameters"]["swing_um"] == 7


def test_a_plain_tiff_has_no_metadata(frames, tmp_path):
    tifffile.imwrite(tmp_path / "plain.tif", frames)
    r = allfocus.stack(tmp_path / "plain.tif")
    assert r.metadata == {"plane_um": None, "um_per_px": None}
    assert r.summary["parameters"]["swing_um"] == 30
