"""docs/python.md's pycro-manager example runs as written."""

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[2] / "docs" / "python.md"


def test_the_pycro_manager_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    [example] = [b for b in blocks if "image_process_fn" in b]
    exec(compile(example, str(DOC), "exec"), {})
