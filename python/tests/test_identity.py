"""`StackResult.save` writes exactly what `allfocus stack` writes for the same
frames and options (summary.json compared without its timings)."""

import json

import numpy as np
import pytest

import allfocus


def summary(d, drop=()):
    s = json.loads((d / "summary.json").read_text())
    for k in ("timings", *drop):
        s.pop(k)
    return s


def assert_same_dirs(a, b, drop=()):
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    for n in names:
        if n == "summary.json":
            assert summary(a, drop) == summary(b, drop)
        else:
            assert (a / n).read_bytes() == (b / n).read_bytes(), n


CASES = {
    "defaults": ([], {}),
    "paper": (["--fusion", "select", "--depth-filter", "none", "--backend", "cpu"],
              {"fusion": "select", "depth_filter": "none", "backend": "cpu"}),
    "options": (["--measure", "mlap", "--area-radius", "2", "--dispersion-radius", "2",
                 "--descending", "--swing", "40", "--halo-radius", "5", "--align", "none",
                 "--backend", "cpu"],
                {"measure": "mlap", "area_radius": 2, "dispersion_radius": 2,
                 "descending": True, "swing_um": 40.0, "halo_radius": 5, "align": "none",
                 "backend": "cpu"}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_folder_stacks_as_the_command_does(case, cli, sim_dir, tmp_path):
    args, kwargs = CASES[case]
    cli("stack", sim_dir, "--out", tmp_path / "cli", *args)
    allfocus.stack(str(sim_dir), **kwargs).save(tmp_path / "py")
    assert_same_dirs(tmp_path / "cli", tmp_path / "py")


@pytest.mark.parametrize("case", sorted(CASES))
def test_an_array_stacks_as_the_command_does(case, cli, sim_dir, tmp_path):
    args, kwargs = CASES[case]
    frames, truth = allfocus.simulate("surface", 3, frame=1, width=96, height=96)
    kwargs = {"swing_um": truth["swing_um"], **kwargs}
    cli("stack", sim_dir, "--out", tmp_path / "cli", *args)
    allfocus.stack(frames, **kwargs).save(tmp_path / "py")
    assert_same_dirs(tmp_path / "cli", tmp_path / "py", drop=("inputs", "plane_files"))


def test_a_moving_stack_is_aligned_and_cropped_as_by_the_command(cli, tmp_path):
    sim = tmp_path / "sim"
    cli("simulate", "--scene", "surface", "--seed", "2", "--frame", "1", "--size", "96x96",
        "--drift", "1", "--rotation", "0.05", "--out", sim)
    cli("stack", sim, "--out", tmp_path / "cli", "--crop", "--backend", "cpu")
    r = allfocus.stack(sim, crop=True, backend="cpu")
    assert r.summary["alignment"]["warped"]
    r.save(tmp_path / "py")
    assert (tmp_path / "py" / "align.json").exists()
    assert_same_dirs(tmp_path / "cli", tmp_path / "py")
    frames, truth = allfocus.simulate("surface", 2, frame=1, width=96, height=96,
                                      drift=1, rotation=0.05)
    allfocus.stack(frames, swing_um=truth["swing_um"], crop=True,
                   backend="cpu").save(tmp_path / "arr")
    assert_same_dirs(tmp_path / "cli", tmp_path / "arr", drop=("inputs", "plane_files"))


def test_a_flickering_stack_is_corrected_as_by_the_command(cli, tmp_path):
    sim = tmp_path / "sim"
    cli("simulate", "--scene", "surface", "--seed", "4", "--frame", "1", "--size", "96x80",
        "--flicker", "10", "--drift", "1", "--out", sim)
    cli("stack", sim, "--out", tmp_path / "cli", "--align-exposure", "--backend", "cpu")
    r = allfocus.stack(sim, align_exposure=True, backend="cpu")
    assert r.summary["alignment"]["exposure"]
    r.save(tmp_path / "py")
    assert_same_dirs(tmp_path / "cli", tmp_path / "py")
    cli("stack", sim, "--out", tmp_path / "cli_none", "--align", "none", "--align-exposure",
        "--backend", "cpu")
    allfocus.stack(sim, align="none", align_exposure=True, backend="cpu").save(tmp_path / "py_none")
    assert_same_dirs(tmp_path / "cli_none", tmp_path / "py_none")


def test_16_bit_frames_stack_as_by_the_command(cli, tmp_path):
    sim = tmp_path / "sim"
    cli("simulate", "--scene", "spheres", "--frame", "1", "--size", "80x64",
        "--bit-depth", "12", "--out", sim)
    cli("stack", sim, "--out", tmp_path / "cli")
    allfocus.stack(sim).save(tmp_path / "py")
    assert (tmp_path / "py" / "aif.tif").exists()
    assert_same_dirs(tmp_path / "cli", tmp_path / "py")
    frames, truth = allfocus.simulate("spheres", 1, frame=1, width=80, height=64,
                                      bit_depth=12)
    assert frames.dtype == np.uint16
    allfocus.stack(list(frames), swing_um=truth["swing_um"]).save(tmp_path / "arr")
    assert_same_dirs(tmp_path / "cli", tmp_path / "arr", drop=("inputs", "plane_files"))


def test_rgb_frames_from_a_multipage_tiff_stack_as_by_the_command(cli, tmp_path):
    tifffile = pytest.importorskip("tifffile")
    frames, _ = allfocus.simulate("surface", 5, frame=1, width=72, height=64)
    rgb = np.stack([frames, frames // 2 + 20, 255 - frames], axis=-1)
    tifffile.imwrite(tmp_path / "rgb.tif", rgb, photometric="rgb")
    cli("stack", tmp_path / "rgb.tif", "--out", tmp_path / "cli", "--swing", "30")
    allfocus.stack(tmp_path / "rgb.tif", swing_um=30).save(tmp_path / "py")
    assert_same_dirs(tmp_path / "cli", tmp_path / "py")
    allfocus.stack(rgb, swing_um=30).save(tmp_path / "arr")
    assert_same_dirs(tmp_path / "cli", tmp_path / "arr", drop=("inputs", "plane_files"))
