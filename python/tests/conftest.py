"""Shared fixtures: the `allfocus` command (for the bit-identity tests) and
small simulated stacks."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def cli_path() -> str:
    """The `allfocus` binary: $ALLFOCUS_BIN, else target/release/allfocus."""
    env = os.environ.get("ALLFOCUS_BIN")
    if env:
        return env
    p = ROOT / "target" / "release" / "allfocus"
    if p.exists():
        return str(p)
    found = shutil.which("allfocus")
    if found:
        return found
    pytest.skip("the allfocus binary is not built (cargo build --release)")


@pytest.fixture(scope="session")
def cli():
    exe = cli_path()

    def run(*args):
        r = subprocess.run([exe, *map(str, args)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return r.stdout

    return run


@pytest.fixture(scope="session")
def sim_dir(tmp_path_factory, cli):
    """A 96x96, 30-plane surface stack written by `allfocus simulate`."""
    d = tmp_path_factory.mktemp("sim")
    cli("simulate", "--scene", "surface", "--seed", "3", "--frame", "1",
        "--size", "96x96", "--out", d)
    return d
