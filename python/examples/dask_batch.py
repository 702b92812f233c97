"""Many stacks on Dask distributed: `allfocus.stack` on every stack of a
folder, one task per stack, writing what `allfocus batch ROOT --out OUT`
writes per stack (OUT/NAME/…; python/tests/test_dask.py checks the bytes).

    python python/examples/dask_batch.py EXPERIMENT/ RESULTS/ [--workers 2]

Stacks are found as `allfocus batch` finds them in the simple cases: every
folder under ROOT holding image files is a stack named by its relative path,
every multi-page TIFF one named by its path without the extension. On a
cluster, replace the LocalCluster by dask-jobqueue's SLURMCluster (docs/python.md).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any, Dict, List, Tuple

IMAGES = {".png", ".jpg", ".jpeg", ".tif", ".tiff"}


def find_stacks(root: Path) -> List[Tuple[str, Path]]:
    """(name, input) of every stack under `root`."""
    stacks = []
    for d, dirs, files in os.walk(root):
        dirs[:] = sorted(x for x in dirs if not x.startswith("."))
        d = Path(d)
        images = [f for f in files if Path(f).suffix.lower() in IMAGES and not f.startswith(".")]
        if "summary.json" in files or not images:
            continue
        rel = d.relative_to(root)
        stacks.append((root.name if rel == Path(".") else rel.as_posix(), d))
    return stacks


def stack_one(name: str, src: str, out: str, options: Dict[str, Any]) -> Dict[str, Any]:
    """One task: stack `src`, write into `out`/`name`; a small report row."""
    import allfocus

    try:
        r = allfocus.stack(src, **options)
        r.save(os.path.join(out, name))
        s = r.summary
        return {"name": name, "status": "ok", "planes": s["planes"],
                "total_s": s["timings"]["total_s"]}
    except (ValueError, OSError, RuntimeError) as e:
        return {"name": name, "status": "failed", "error": str(e)}


def run(root: Path, out: Path, client: Any, **options: Any) -> List[Dict[str, Any]]:
    """Stacks every stack of `root` on the Dask `client`'s workers."""
    stacks = find_stacks(Path(root))
    futures = [client.submit(stack_one, name, str(src), str(out), options, key=f"stack-{name}")
               for name, src in stacks]
    return client.gather(futures)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args()
    from dask.distributed import Client, LocalCluster

    # One thread per worker: each stack already uses every core of its
    # worker through the library's thread pool.
    with LocalCluster(n_workers=a.workers, threads_per_worker=1) as cluster, \
            Client(cluster) as client:
        for row in run(a.root, a.out, client):
            print(row)


if __name__ == "__main__":
    main()
