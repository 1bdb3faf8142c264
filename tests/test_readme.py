"""Every Python block of the README runs, in order, on a fresh folder, as a user would paste
them (offline: nothing is downloaded)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks(text: str) -> list[str]:
    """The ```python fenced blocks of a Markdown text, in order."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_python_blocks_are_found():
    blocks = python_blocks("x\n```python\na = 1\n```\n```bash\nls\n```\n```python\nb = a\n```\n")
    assert blocks == ["a = 1\n", "b = a\n"]


def test_every_readme_python_block_runs(tmp_path):
    blocks = python_blocks(README.read_text())
    assert blocks, "the README shows no Python"
    script = tmp_path / "readme_blocks.py"
    script.write_text("\n".join(blocks))
    proc = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=900
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    # the quickstart prints what it segmented: the route and the label map's size
    assert "geomprompt (64, 96)" in proc.stdout, proc.stdout[-2000:]
