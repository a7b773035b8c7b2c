"""The documentation site builds with ``mkdocs build --strict`` (a broken link or anchor, a
page missing from the nav, a docstring that does not parse, a configuration key without a
meaning: each fails it), its API pages cover every public package, and the exit codes it
documents are the command line's."""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

import rehabgp
from rehabgp import cli

ROOT = Path(__file__).parents[1]
DOCS_EXTRA = ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")


def _missing_docs_extra() -> list[str]:
    return [m for m in DOCS_EXTRA if importlib.util.find_spec(m.split(".")[0]) is None
            or importlib.util.find_spec(m) is None]


@pytest.mark.slow
@pytest.mark.skipif(bool(_missing_docs_extra()),
                    reason="the site needs the docs extra (pip install -e '.[docs]'): "
                    f"missing {', '.join(_missing_docs_extra())}")
def test_site_builds_strictly(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                           str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True,
                          timeout=600, env={**__import__("os").environ,
                                            "NO_MKDOCS_2_WARNING": "1"})
    assert proc.returncode == 0, proc.stderr[-4000:]
    site = tmp_path / "site"
    # the generated parts are there: every configuration table, every command, the API
    config = (site / "reference" / "configuration" / "index.html").read_text()
    from rehabgp.experiments.config import DEFAULTS

    for table in DEFAULTS:
        assert f'id="{table}"' in config, table
    commands = (site / "reference" / "cli" / "index.html").read_text()
    for name in ("simulate", "reproduce", "run", "sweep", "identify", "cache"):
        assert f"rehabgp {name}" in commands, name
    api = (site / "reference" / "api" / "gp" / "index.html").read_text()
    assert 'id="rehabgp.gp.UniversalKriging"' in api
    assert (site / "changelog" / "index.html").read_text().count("Deprecation policy") >= 1


def _public_packages() -> set[str]:
    names = {"rehabgp"}
    for m in pkgutil.iter_modules(rehabgp.__path__, "rehabgp."):
        if not m.name.rsplit(".", 1)[1].startswith("_") and getattr(
                importlib.import_module(m.name), "__all__", None):
            names.add(m.name)
    return names


def test_every_public_package_has_an_api_page():
    marked = set()
    for page in (ROOT / "docs" / "reference" / "api").glob("*.md"):
        marked |= set(re.findall(r"^<!-- generated: api(?:-index)? ([\w.]+) -->$",
                                 page.read_text(), re.M))
    assert _public_packages() <= marked, sorted(_public_packages() - marked)


def test_documented_exit_codes_are_the_cli_s():
    text = (ROOT / "docs" / "reference" / "exit-codes.md").read_text()
    codes = {int(c) for c in re.findall(r"^\| (\d+) \|", text, re.M)}
    assert codes == {0, cli.EXIT_FAILED, cli.EXIT_INPUT, cli.EXIT_INTERNAL,
                     cli.EXIT_INTERRUPTED}
