"""`allfocus.locate` gives `allfocus locate`'s locate.json (timings aside)."""

import json

import pytest

import allfocus


def report(path):
    r = json.loads(path.read_text())
    r.pop("timings_ms")
    return r


@pytest.fixture(scope="module")
def hand(tmp_path_factory, cli):
    d = tmp_path_factory.mktemp("hand")
    cli("simulate", "--scene", "microhand", "--frame", "1", "--size", "256x256",
        "--out", d)
    return d


def test_locate_on_frames_is_the_command_s(cli, hand, tmp_path):
    cli("locate", hand, "--out", tmp_path / "cli")
    got = allfocus.locate(hand, out=tmp_path / "py")
    want = report(tmp_path / "cli" / "locate.json")
    got.pop("timings_ms")
    assert got == want
    assert report(tmp_path / "py" / "locate.json") == want
    assert (tmp_path / "py" / "overlay.png").read_bytes() == \
        (tmp_path / "cli" / "overlay.png").read_bytes()
    assert len(want["fingers"]) == 2


def test_locate_on_a_result_is_the_command_s_on_its_folder(cli, hand, tmp_path):
    r = allfocus.stack(hand)
    r.save(tmp_path / "res")
    cli("locate", tmp_path / "res", "--out", tmp_path / "cli", "--um-per-px", "0.5")
    want = report(tmp_path / "cli" / "locate.json")
    for got in (allfocus.locate(r, um_per_px=0.5),
                allfocus.locate(tmp_path / "res", um_per_px=0.5)):
        got.pop("timings_ms")
        assert got == want
    assert want["swing_um"] == r.summary["parameters"]["swing_um"]


def test_locate_errors():
    with pytest.raises(TypeError):
        allfocus.locate(42)
    with pytest.raises(TypeError, match="unexpected"):
        allfocus.locate("x", swing=3)
    with pytest.raises(FileNotFoundError):
        allfocus.locate("/nonexistent/stack")
    r = allfocus.stack(allfocus.simulate("surface", 1, width=64, height=64, frame=1)[0])
    with pytest.raises(ValueError, match="focal images"):
        allfocus.locate(r, method="silhouette")
    with pytest.raises(ValueError, match="um_per_px"):
        allfocus.locate(r, um_per_px=-1)
