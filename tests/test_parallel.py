"""rehabgp._parallel.process_map: workers show warnings as the calling process does."""

import warnings

from rehabgp._parallel import process_map


def _one_line(message, category, filename, lineno, file=None, line=None):
    print(f"one-line: {message}", flush=True)


def _warn(x):
    warnings.warn(f"item {x}", RuntimeWarning, stacklevel=1)
    return 2 * x


def test_workers_show_warnings_with_the_callers_showwarning(capfd):
    with warnings.catch_warnings():
        warnings.showwarning = _one_line
        results = dict(process_map(_warn, [1, 2], workers=2))
    assert results == {0: 2, 1: 4}
    out, err = capfd.readouterr()
    assert sorted(line for line in out.splitlines() if line.startswith("one-line")) == [
        "one-line: item 1", "one-line: item 2"]
    assert "RuntimeWarning" not in err


def test_a_showwarning_that_cannot_be_sent_leaves_the_default(capfd):
    with warnings.catch_warnings():
        warnings.showwarning = lambda *a, **k: None  # a lambda does not pickle
        results = dict(process_map(_warn, [3], workers=1))
    assert results == {0: 6}
    assert "RuntimeWarning: item 3" in capfd.readouterr().err
