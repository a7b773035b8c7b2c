"""Code named by a configuration runs only from inside its folder tree, and modules are
imported by name only on request (``resolve_reference``'s ``allow_outside`` / ``allow_import``)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from rehabgp._errors import UserCodeError
from rehabgp.dynamics import resolve_reference

CODE = "import numpy as np\n\ndef h(t, q, qd):\n    return np.array([1.0, 2.0])\n"


@pytest.fixture
def tree(tmp_path):
    """tmp/outside.py, tmp/a/b/config-folder/{inside.py, sub/deep.py, link.py -> outside}."""
    (tmp_path / "outside.py").write_text(CODE)
    base = tmp_path / "a" / "b" / "cfg"
    (base / "sub").mkdir(parents=True)
    (base / "inside.py").write_text(CODE)
    (base / "sub" / "deep.py").write_text(CODE)
    (base / "link.py").symlink_to(tmp_path / "outside.py")
    (tmp_path / "extmod_rehabgp_test.py").write_text(CODE)
    return base


@pytest.mark.parametrize("ref", ["inside.py:h", "inside:h", "sub/deep.py:h", "sub.deep:h",
                                 "./sub/../inside.py:h"])
def test_files_inside_the_tree_are_allowed(tree, ref):
    assert resolve_reference(ref, tree)(0, 0, 0).tolist() == [1.0, 2.0]


@pytest.mark.parametrize("ref", ["../../../outside.py:h", "link.py:h", "sub/../../cfg/../x.py:h"])
def test_files_outside_the_tree_are_refused(tree, ref):
    with pytest.raises(ValueError, match="outside the configuration's folder") as info:
        resolve_reference(ref, tree)
    assert "--allow-code-outside-config" in str(info.value)
    assert "\n" not in str(info.value)


def test_absolute_path_is_refused_unless_allowed(tree):
    ref = f"{tree.parent.parent.parent / 'outside.py'}:h"
    with pytest.raises(ValueError, match="allow-code-outside-config"):
        resolve_reference(ref, tree)
    assert resolve_reference(ref, tree, allow_outside=True)(0, 0, 0).tolist() == [1.0, 2.0]
    assert resolve_reference("../../../outside.py:h", tree, allow_outside=True) is not None


def test_import_by_name_needs_allow_import_when_read_from_a_config(tree, monkeypatch):
    monkeypatch.syspath_prepend(str(tree.parent.parent.parent))
    with pytest.raises(ValueError, match="--allow-import") as info:
        resolve_reference("extmod_rehabgp_test:h", tree)
    assert "'extmod_rehabgp_test'" in str(info.value)
    fn = resolve_reference("extmod_rehabgp_test:h", tree, allow_import=True)
    assert fn(0, 0, 0).tolist() == [1.0, 2.0]
    # without a base folder (a reference written in Python code) importing stays allowed
    assert resolve_reference("extmod_rehabgp_test:h") is fn
    with pytest.raises(ValueError, match="--allow-import"):
        resolve_reference("extmod_rehabgp_test:h", allow_import=False)


def test_rehabgp_modules_are_always_allowed(tree):
    fn = resolve_reference("rehabgp.dynamics.scenarios:zero", tree)
    assert fn.__name__ == "zero"


def test_user_code_raising_at_import_is_a_user_code_error(tree):
    (tree / "bad.py").write_text("raise KeyError('nope')\n")
    with pytest.raises(UserCodeError, match=r"while importing .*bad.py: raised KeyError") as info:
        resolve_reference("bad.py:h", tree)
    assert info.value.function == "bad.py:h"
    assert isinstance(info.value, ValueError)  # compatible with earlier callers


def test_missing_file_and_malformed(tree):
    with pytest.raises(ValueError, match="no such file"):
        resolve_reference("nope.py:h", tree)
    for ref in (":h", "x.py:", "x"):
        with pytest.raises(ValueError, match="module:function"):
            resolve_reference(ref, tree)
    assert sys.modules.get("_rehabgp_user_nope") is None
    np.testing.assert_array_equal(resolve_reference("inside.py:h", str(tree))(0, 0, 0), [1, 2])
