"""The Python API: arrays in and out, Stacker, simulate, errors, GIL."""

import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import allfocus

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def sim():
    return allfocus.simulate("surface", 3, frame=1, width=96, height=80)


def test_version_is_the_crate_s():
    text = (ROOT / "Cargo.toml").read_text()
    version = re.search(r'^version = "([^"]+)"', text, re.M).group(1)
    assert allfocus.__version__ == version


def test_stack_gives_numpy_outputs_and_the_summary(sim):
    frames, truth = sim
    assert frames.shape == (30, 80, 96) and frames.dtype == np.uint8
    r = allfocus.stack(frames, swing_um=truth["swing_um"])
    assert r.aif.shape == (80, 96) and r.aif.dtype == np.uint8
    assert r.index.dtype == np.uint16 and r.index.max() < 30
    assert r.height.dtype == np.uint8
    assert r.depth_um.dtype == np.float32 and r.depth_um.shape == (80, 96)
    assert r.depth_raw_um.shape == (80, 96)
    assert r.mask.dtype == np.bool_
    assert r.confidence.dtype == np.float32
    assert r.depth_color.shape == (80, 96, 3)
    s = r.summary
    assert (s["width"], s["height"], s["planes"]) == (96, 80, 30)
    assert s["parameters"]["area_radius"] == 7 and s["parameters"]["fusion"] == "depth"
    assert s["outputs"][-1] == "summary.json"
    # Depth error against the truth: a sanity bound.
    err = np.abs(r.depth_um - truth["depth_um"])[truth["depth_mask"]]
    assert np.median(err) < 3 * truth["plane_um"]


def test_a_sequence_and_a_strided_array_give_the_same_result(sim):
    frames, _ = sim
    want = allfocus.stack(frames, backend="cpu")
    seq = allfocus.stack([f for f in frames], backend="cpu")
    assert np.array_equal(seq.aif, want.aif) and np.array_equal(seq.depth_um, want.depth_um)
    # Non-contiguous (every other column of a wider array) and negative strides.
    wide = np.zeros((30, 80, 192), np.uint8)
    wide[:, :, ::2] = frames
    strided = allfocus.stack(wide[:, :, ::2], backend="cpu")
    assert np.array_equal(strided.aif, want.aif)
    flipped = allfocus.stack(frames[::-1], descending=True, backend="cpu")
    assert np.array_equal(flipped.index, want.index)
    fortran = allfocus.stack(np.asfortranarray(frames), backend="cpu")
    assert np.array_equal(fortran.height, want.height)


def test_save_writes_the_stack_command_s_files(sim, tmp_path):
    frames, _ = sim
    r = allfocus.stack(frames)
    files = r.save(tmp_path / "out")
    names = [Path(f).name for f in files]
    assert names == r.summary["outputs"]
    for n in ("aif.png", "height.png", "index.png", "depth.tif", "depth_raw.tif",
              "mask.png", "depth_color.png", "confidence.tif", "summary.json"):
        assert (tmp_path / "out" / n).is_file()


def test_the_stacker_streams_and_is_reusable(sim):
    frames, truth = sim
    st = allfocus.Stacker(96, 80, 30, swing_um=truth["swing_um"], backend="cpu")
    results = []
    for sweep in range(2):
        order = range(30) if sweep == 0 else reversed(range(30))
        for k in order:
            st.push(frames[k], k)
        assert st.planes_pushed == 30
        results.append(st.finish())
    want = allfocus.stack(frames, swing_um=truth["swing_um"], align="none",
                          fusion="select", backend="cpu")
    for r in results:
        assert np.array_equal(r.index, want.index)
        assert np.array_equal(r.aif, want.aif)
        assert np.array_equal(r.depth_um, want.depth_um)
    fused = allfocus.Stacker(96, 80, 30, swing_um=truth["swing_um"], fusion="depth",
                             backend="cpu")
    for k in range(30):
        fused.push(frames[k], k)
    want = allfocus.stack(frames, swing_um=truth["swing_um"], align="none", backend="cpu")
    assert np.array_equal(fused.finish().aif, want.aif)


def test_rgb_and_16_bit_stackers():
    rgb = np.random.default_rng(1).integers(0, 255, (4, 20, 24, 3), dtype=np.uint8)
    st = allfocus.Stacker(24, 20, 4, format="rgb8", backend="cpu")
    for k in range(4):
        st.push(rgb[k], k)
    assert st.finish().aif.shape == (20, 24, 3)
    g16 = np.random.default_rng(2).integers(0, 4095, (3, 20, 24), dtype=np.uint16)
    st = allfocus.Stacker(24, 20, 3, format="gray16", backend="cpu")
    for k in range(3):
        st.push(g16[k], k)
    assert st.finish().aif.dtype == np.uint16


def test_the_gil_is_released_while_rust_computes():
    frames, _ = allfocus.simulate("surface", 1, frame=2, width=384, height=384)
    ticks = []
    done = threading.Event()

    def tick():
        while not done.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    t = threading.Thread(target=tick)
    t.start()
    time.sleep(0.01)
    before = len(ticks)
    start = time.perf_counter()
    allfocus.stack(frames, backend="cpu")
    took = time.perf_counter() - start
    during = len(ticks) - before
    done.set()
    t.join()
    # A held GIL would starve the ticking thread for the whole call.
    assert took < 0.05 or during >= 3, (took, during)


def test_simulate_returns_frames_and_truth():
    frames, truth = allfocus.simulate("microhand", 1, width=128, height=128, frame=1)
    assert frames.shape == (30, 128, 128)
    assert truth["scene"] == "microhand" and truth["planes"] == 30
    assert truth["aif"].shape == (128, 128) and truth["depth_um"].dtype == np.float32
    assert len(truth["fingers"]) == 2


# Item 6: bad input is a Python exception, never a crash or a hang.

def test_bad_arrays_raise():
    good = np.zeros((3, 16, 16), np.uint8)
    with pytest.raises(TypeError, match="dtype"):
        allfocus.stack(good.astype(np.float32))
    with pytest.raises(TypeError, match="dtype"):
        allfocus.stack(good.astype(np.int16))
    with pytest.raises(ValueError, match="shape"):
        allfocus.stack(good[0])
    with pytest.raises(ValueError, match="shape"):
        allfocus.stack(np.zeros((3, 16, 16, 2), np.uint8))
    with pytest.raises(ValueError, match="no frames"):
        allfocus.stack(good[:0])
    with pytest.raises(ValueError, match="no frames"):
        allfocus.stack([])
    with pytest.raises(ValueError, match="same size"):
        allfocus.stack([good[0], np.zeros((16, 17), np.uint8)])
    with pytest.raises(ValueError, match="same size"):
        allfocus.stack([good[0], np.zeros((16, 16), np.uint16)])
    with pytest.raises(TypeError):
        allfocus.stack(42)
    with pytest.raises(TypeError, match="unexpected keyword"):
        allfocus.stack(good, swing=3)
    with pytest.raises(ValueError, match="swing"):
        allfocus.stack(good, swing_um=-1)
    with pytest.raises(ValueError, match="measure"):
        allfocus.stack(good, measure="sharpness")
    with pytest.raises(ValueError, match="depth_filter"):
        allfocus.stack(good, depth_filter="gauss")
    with pytest.raises(ValueError):
        allfocus.stack(good, area_radius=10_000)
    with pytest.raises(TypeError):
        allfocus.stack(good, area_radius=-1)


def test_bad_pushes_raise():
    st = allfocus.Stacker(16, 16, 3, backend="cpu")
    f = np.zeros((16, 16), np.uint8)
    with pytest.raises(ValueError, match="out of range"):
        st.push(f, 3)
    with pytest.raises(ValueError, match="out of range"):
        st.push(f, -1)
    with pytest.raises(ValueError, match="size"):
        st.push(np.zeros((16, 15), np.uint8), 0)
    with pytest.raises(ValueError, match="format"):
        st.push(np.zeros((16, 16), np.uint16), 0)
    with pytest.raises(TypeError):
        st.push(f.astype(np.float64), 0)
    with pytest.raises(ValueError, match="no frames"):
        st.finish()
    st.push(f, 1)
    with pytest.raises(ValueError, match="twice"):
        st.push(f, 1)
    st.push(f[:, ::-1], 0)
    assert st.finish().index.shape == (16, 16)
    with pytest.raises(ValueError, match="format"):
        allfocus.Stacker(16, 16, 3, format="rgb16")
    with pytest.raises(ValueError):
        allfocus.Stacker(0, 16, 3)


def test_bad_paths_raise(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing"):
        allfocus.stack(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(OSError, match="no image files"):
        allfocus.stack(tmp_path / "empty")
    (tmp_path / "bad.png").write_bytes(b"not a png")
    (tmp_path / "bad2.png").write_bytes(b"not a png")
    with pytest.raises(OSError):
        allfocus.stack([tmp_path / "bad.png", tmp_path / "bad2.png"])
    r = allfocus.stack(np.zeros((2, 8, 8), np.uint8))
    (tmp_path / "file").write_text("x")
    with pytest.raises(OSError):
        r.save(tmp_path / "file")
