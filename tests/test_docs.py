"""The Python examples of the README and of docs/ run as written: each file's ```python
blocks, in order, as one script in a fresh folder (blocks marked ```python fragment are
sketches with placeholders and are skipped)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: what a file's examples read that an earlier command writes
SETUP = {"compensator.md": ["reproduce", "example3", "--out", "results", "--quiet"]}
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def _script(path: Path) -> str:
    return "\n".join(BLOCK.findall(path.read_text()))


def test_every_doc_file_with_python_examples_is_collected():
    with_examples = [p.name for p in DOCS if _script(p).strip()]
    assert "README.md" in with_examples and len(with_examples) >= 4
    for name in SETUP:
        assert name in [p.name for p in DOCS]


@pytest.mark.slow
@pytest.mark.parametrize("path", [p for p in DOCS if _script(p).strip()], ids=lambda p: p.name)
def test_doc_examples_run(path, tmp_path):
    if path.name in SETUP:
        rehabgp = Path(sys.executable).with_name("rehabgp")
        subprocess.run([str(rehabgp), *SETUP[path.name]], cwd=tmp_path, check=True,
                       timeout=600)
    script = tmp_path / f"doc_{path.stem}.py"  # a file: numba's cache=True needs one
    script.write_text(_script(path))
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, f"{path.name}:\n{proc.stderr[-3000:]}"
