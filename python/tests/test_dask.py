"""Stacks on Dask distributed (LocalCluster, 2 workers) write what
`allfocus batch` writes."""

import json
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))


def test_dask_writes_batch_s_outputs(cli, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    import dask_batch

    root = tmp_path / "exp"
    for i, (scene, size) in enumerate([("surface", "64x64"), ("spheres", "80x64"),
                                       ("surface", "72x72")]):
        sim = tmp_path / f"sim{i}"
        cli("simulate", "--scene", scene, "--seed", i + 1, "--frame", "1", "--size", size,
            "--out", sim)
        dest = root / f"day{i % 2}" / f"s{i}"
        dest.mkdir(parents=True)
        for f in sim.glob("frame_*.png"):
            shutil.copy(f, dest / f.name)
    cli("batch", root, "--out", tmp_path / "batch")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        rows = dask_batch.run(root, tmp_path / "dask", client)
    assert [r["status"] for r in rows] == ["ok"] * 3
    for name in ("day0/s0", "day1/s1", "day0/s2"):
        a, b = tmp_path / "batch" / name, tmp_path / "dask" / name
        names = sorted(p.name for p in a.iterdir())
        assert names == sorted(p.name for p in b.iterdir())
        for n in names:
            if n == "summary.json":
                sa, sb = (json.loads((d / n).read_text()) for d in (a, b))
                for s in (sa, sb):
                    s.pop("timings")
                    # batch chooses the backend once for the whole batch.
                    s.pop("backend_reason")
                assert sa == sb
            else:
                assert (a / n).read_bytes() == (b / n).read_bytes(), (name, n)
