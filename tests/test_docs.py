"""The Python examples of the README and of every page of the site (docs/, recursively) run as
written: each file's ```python blocks, in order, as one script in a fresh folder (blocks marked
```python fragment are sketches with placeholders and are skipped). A figure a page shows is
the one its code writes, and the output files' reference names every field a run writes."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
#: a page whose examples read what another page's examples write runs in a copy of that
#: page's folder, so that the long run (the reproduction of example 3) runs once
AFTER = {"compensator.md": "tutorials/reproduce.md"}
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)
#: ``<!-- written by: PATH -->`` on the line before an image: PATH is where the page's code
#: writes the figure, relative to the folder the code runs in
FIGURE = re.compile(r"^<!-- written by: (\S+) -->\n!\[[^\]]*\]\(([^)]+)\)", re.M)


def _name(path: Path) -> str:
    return path.relative_to(ROOT / "docs").as_posix() if path.parent != ROOT else path.name


def _script(path: Path) -> str:
    return "\n".join(BLOCK.findall(path.read_text()))


WITH_EXAMPLES = [p for p in DOCS if _script(p).strip()]


def test_every_doc_file_with_python_examples_is_collected():
    names = [_name(p) for p in WITH_EXAMPLES]
    assert "README.md" in names and len(names) >= 12, names
    for later, earlier in AFTER.items():
        assert later in names and earlier in names
    # the tutorials are pages whose code runs
    assert {f"tutorials/{p.name}" for p in (ROOT / "docs" / "tutorials").glob("*.md")} <= set(names)


class _Pages:
    """Runs each page's script once per test session, in its own folder."""

    def __init__(self, base: Path):
        self.base, self.done = base, {}

    def run(self, name: str) -> Path:
        if name in self.done:
            return self.done[name]
        path = ROOT / name if name == "README.md" else ROOT / "docs" / name
        folder = self.base / name.replace("/", "__")
        if name in AFTER:
            shutil.copytree(self.run(AFTER[name]), folder)
        else:
            folder.mkdir()
        script = folder / f"doc_{path.stem}.py"  # a file: numba's cache=True needs one
        script.write_text(_script(path))
        env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}"
                   f"{os.environ.get('PATH', '')}")
        proc = subprocess.run([sys.executable, str(script)], cwd=folder, capture_output=True,
                              text=True, timeout=900, env=env)
        assert proc.returncode == 0, f"{name}:\n{proc.stderr[-3000:]}"
        self.done[name] = folder
        return folder


@pytest.fixture(scope="module")
def pages(tmp_path_factory):
    return _Pages(tmp_path_factory.mktemp("pages"))


def _same_figure(written: Path, shown: Path) -> float:
    """RMS difference of two PNGs' pixels (0..1), inf when their sizes differ."""
    from matplotlib.image import imread

    a, b = imread(written), imread(shown)
    if a.shape != b.shape:
        return float("inf")
    return float(np.sqrt(np.mean((a - b) ** 2)))


@pytest.mark.slow
@pytest.mark.parametrize("path", WITH_EXAMPLES, ids=_name)
def test_doc_examples_run(path, pages):
    folder = pages.run(_name(path))
    for written, shown in FIGURE.findall(path.read_text()):
        made, committed = folder / written, (path.parent / shown).resolve()
        assert made.is_file(), f"{_name(path)}: the code did not write {written}"
        if os.environ.get("REHABGP_UPDATE_DOC_FIGURES") == "1":
            shutil.copyfile(made, committed)  # regenerate; the diff shows in git
        # The same code on the same inputs draws the same pixels (RMS 0 on the development
        # host); 0.02 leaves room for another CPU's last bits moving antialiased lines by
        # a fraction of a pixel, while other data is far above it (example 3's joint-2
        # figure against its joint-1 figure, same layout: RMS 0.09)
        rms = _same_figure(made, committed)
        assert rms < 0.02, (f"{shown} is stale against what {_name(path)} writes "
                            f"(RMS {rms:.3g}); rerun with REHABGP_UPDATE_DOC_FIGURES=1")


def _documented_names() -> set[str]:
    return set(re.findall(r"`([^`]+)`", (ROOT / "docs/reference/outputs.md").read_text()))


@pytest.mark.slow
def test_output_reference_names_every_field_a_run_writes(pages):
    """Every key of metrics.json (two levels) and timing.json and every member of data.npz
    and gp.npz that example 3's reproduction writes is named on the output files' page."""
    run = pages.run("tutorials/reproduce.md") / "results" / "example3"
    named = _documented_names()
    metrics = json.loads((run / "metrics.json").read_text())
    keys = set(metrics) | {k for v in metrics.values() if isinstance(v, dict) for k in v}
    keys |= set(json.loads((run / "timing.json").read_text()))
    for npz in ("data.npz", "gp.npz"):
        with np.load(run / npz) as members:
            for member in members.files:
                name = member.removeprefix("a_")
                # a control run's series are named as the identification run's
                name = re.sub(r"^control_[a-z_]+?_(t|q|qd|tau|h|h_true|h_hat)$", r"ident_\1",
                              name)
                keys.add("stream_*" if name.startswith("stream_") else name)
    missing = sorted(keys - named)
    assert not missing, f"docs/reference/outputs.md does not name {missing}"
