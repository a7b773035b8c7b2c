"""Package surface: lazy optional imports, public API docs, version, progress bar."""

from __future__ import annotations

import inspect
import io
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import rehabgp
from rehabgp._progress import Progress

ROOT = Path(__file__).resolve().parents[1]
OPTIONAL = ("mujoco", "sklearn", "smt")


def test_import_and_analytic_simulation_do_not_import_optional_dependencies():
    code = (
        "import sys\n"
        "import rehabgp, rehabgp.cli\n"
        "rehabgp.cli.build_parser()\n"
        f"opt = {OPTIONAL!r}\n"
        "assert not [m for m in opt if m in sys.modules], [m for m in opt if m in sys.modules]\n"
        "rehabgp.simulate(0.01, 1e-3, dynamics='eq35', controller=rehabgp.FeedbackLinearization(),"
        " estimator=rehabgp.FiniteTimeEstimator())\n"
        "assert not [m for m in opt if m in sys.modules], [m for m in opt if m in sys.modules]\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"


def test_all_names_exist_and_are_documented():
    names = rehabgp.__all__
    assert len(names) == len(set(names))
    for name in names:
        assert hasattr(rehabgp, name), name
        obj = getattr(rehabgp, name)
        if inspect.isclass(obj) or inspect.isfunction(obj):
            doc = obj.__doc__  # a class's __doc__ is not inherited
            assert doc and doc.strip(), f"{name} has no docstring"
    assert rehabgp.__doc__ and rehabgp.__doc__.strip()
    # the registry is exported as the mapping of scenario factories, each documented
    for factory_name, factory in rehabgp.SCENARIOS.items():
        assert factory.__doc__ and factory.__doc__.strip(), factory_name


def test_public_methods_of_exported_classes_are_documented():
    missing = []
    for name in rehabgp.__all__:
        cls = getattr(rehabgp, name)
        if not inspect.isclass(cls) or issubclass(cls, BaseException):
            continue
        for attr, value in vars(cls).items():
            if attr.startswith("_"):
                continue
            fn = value.fget if isinstance(value, property) else value
            if isinstance(fn, classmethod | staticmethod):
                fn = fn.__func__
            # an override may inherit the documented contract of the base method
            doc = inspect.getdoc(getattr(cls, attr)) if not isinstance(value, property) \
                else inspect.getdoc(value)
            if inspect.isfunction(fn) and not (doc and doc.strip()):
                missing.append(f"{name}.{attr}")
    assert not missing, missing


def test_version_matches_pyproject():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert rehabgp.__version__ == meta["project"]["version"]
    parts = rehabgp.__version__.split(".")
    assert len(parts) == 3 and all(p.isdigit() for p in parts)


def test_version_matches_installed_metadata():
    from importlib.metadata import version

    assert version("rehabgp") == rehabgp.__version__


def test_version_on_the_command_line_and_in_the_changelog():
    out = subprocess.run([sys.executable, "-m", "rehabgp.cli", "--version"], capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == f"rehabgp {rehabgp.__version__}"
    changelog = (ROOT / "CHANGELOG.md").read_text()
    assert f"\n## [{rehabgp.__version__}]" in changelog and "## [Unreleased]" in changelog
    assert "## Deprecation policy" in changelog


# --- progress bar ---------------------------------------------------------------------------
class FakeTTY(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_draws_nothing_on_a_non_tty_stream():
    stream = io.StringIO()
    bar = Progress(total=10.0, label="sim", delay=0.0, stream=stream)
    assert not bar.enabled
    for v in (0.0, 5.0, 10.0):
        bar.update(v)
    bar.close()
    assert stream.getvalue() == ""


def test_progress_draws_on_a_tty_after_the_delay():
    stream = FakeTTY()
    bar = Progress(total=4.0, label="sim", delay=0.0, stream=stream)
    assert bar.enabled
    bar.update(2.0)
    first = stream.getvalue()
    assert first == "\rsim [" + "#" * 15 + "." * 15 + "]  50.0%"
    bar.update(9.0)  # clamped to 100 %
    assert stream.getvalue()[len(first):] == "\rsim [" + "#" * 30 + "] 100.0%"
    bar.update(-1.0)  # clamped to 0 %
    assert stream.getvalue().endswith("\rsim [" + "." * 30 + "]   0.0%")
    bar.close()
    assert stream.getvalue().endswith("\n")
    assert stream.getvalue().count("\n") == 1


@pytest.mark.parametrize("kwargs", [dict(enabled=False, delay=0.0), dict(delay=3600.0)])
def test_progress_stays_silent_when_disabled_or_before_the_delay(kwargs):
    stream = FakeTTY()
    bar = Progress(total=1.0, label="x", stream=stream, **kwargs)
    bar.update(0.5)
    bar.close()
    assert stream.getvalue() == ""


def test_progress_with_non_positive_total_does_not_divide_by_zero():
    stream = FakeTTY()
    bar = Progress(total=0.0, label="z", delay=0.0, stream=stream)
    bar.update(0.0)
    bar.close()
    assert stream.getvalue() == "\rz [" + "." * 30 + "]   0.0%\n"


def test_progress_defaults_to_stderr(monkeypatch):
    fake = FakeTTY()
    monkeypatch.setattr(sys, "stderr", fake)
    bar = Progress(total=1.0, label="e", delay=0.0)
    bar.update(1.0)
    bar.close()
    assert fake.getvalue() == "\re [" + "#" * 30 + "] 100.0%\n"


def test_ci_runs_the_readme_test_command_verbatim():
    """CI must check what a new user runs: `.ci/run` holds the Quickstart's test command (the
    one installing the ``test`` extra) as one line, unchanged."""
    quickstart = (ROOT / "README.md").read_text().split("## Quickstart", 1)[1].split("\n## ")[0]
    commands = [line for line in quickstart.splitlines() if '.[test]"' in line]
    assert len(commands) == 1, commands
    assert commands[0] in (ROOT / ".ci" / "run").read_text().splitlines()
