"""The napari plugin's reader, sample and widget function, without Qt."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import allfocus
from allfocus import _napari


def test_the_manifest_names_the_functions():
    text = (Path(allfocus.__file__).parent / "napari.yaml").read_text()
    for fn in ("napari_get_reader", "sample_microhand", "all_in_focus"):
        assert f"allfocus._napari:{fn}" in text


def test_reader_reads_folders_and_tiffs(cli, sim_dir, tmp_path):
    assert _napari.napari_get_reader(str(tmp_path / "x.txt")) is None
    reader = _napari.napari_get_reader(str(sim_dir))
    [(data, meta, kind)] = reader(str(sim_dir))
    assert kind == "image" and data.shape == (30, 96, 96)
    frames, _ = allfocus.simulate("surface", 3, frame=1, width=96, height=96)
    assert np.array_equal(data, frames)
    tifffile = pytest.importorskip("tifffile")
    tifffile.imwrite(tmp_path / "z.tif", frames, imagej=True, resolution=(2.0, 2.0),
                     metadata={"spacing": 1.5, "unit": "um", "axes": "ZYX"})
    [(data, meta, _)] = _napari.napari_get_reader(str(tmp_path / "z.tif"))(
        str(tmp_path / "z.tif"))
    assert meta["scale"] == pytest.approx((1.5, 0.5, 0.5))


def test_sample_and_widget_give_scaled_layers():
    [(frames, meta, kind)] = _napari.sample_microhand()
    assert frames.shape == (60, 512, 512) and kind == "image"
    layer = SimpleNamespace(data=frames[:, :128, :128], scale=meta["scale"], name="hand")
    (aif, am, ak), (depth, dm, dk) = _napari.all_in_focus(layer, backend="cpu")
    assert aif.shape == (128, 128) and depth.dtype == np.float32
    assert am["scale"] == pytest.approx(meta["scale"][1:])
    assert dm["contrast_limits"][1] == pytest.approx(meta["scale"][0] * 60)
    with pytest.raises(ValueError):
        _napari.all_in_focus(SimpleNamespace(data=frames[0], scale=(1, 1), name="x"))
