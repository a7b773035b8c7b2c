"""Sizes of src/rehabgp: no function over 80 lines of code, no class over 400 lines.

A function's lines of code are the lines of its ``def`` (nested functions included) that hold
a token other than a comment, without its docstrings; a class's size is its span in the file,
documentation included (what a reader scrolls through). Read with ``ast`` and ``tokenize``,
nothing is imported. A unit that must stay larger goes into ``ALLOWED`` with its reason; an
entry that no longer exceeds its limit fails too, so the list does not go stale.
"""

from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "rehabgp"
FUNCTION_LIMIT = 80  # lines of code
CLASS_LIMIT = 400  # lines
_LAYOUT = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
           tokenize.ENDMARKER}

#: "path:qualified name" -> why it may exceed its limit
ALLOWED: dict[str, str] = {}


def _code_lines(text: str, tree: ast.Module) -> set[int]:
    lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type not in _LAYOUT:
            lines.update(range(tok.start[0], tok.end[0] + 1))
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) \
                and ast.get_docstring(node, clean=False) is not None:
            lines.difference_update(range(node.body[0].lineno, node.body[0].end_lineno + 1))
    return lines


def _units(path: Path):
    """``(qualified name, kind, size)`` of every function and class of ``path``."""
    text = path.read_text()
    tree = ast.parse(text)
    code = _code_lines(text, tree)

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}"
                if isinstance(child, ast.ClassDef):
                    yield name, "class", child.end_lineno - child.lineno + 1
                else:
                    yield name, "function", sum(1 for line in code
                                                if child.lineno <= line <= child.end_lineno)
                yield from visit(child, f"{name}.")
            else:
                yield from visit(child, prefix)

    yield from visit(tree, "")


def _oversized() -> dict[str, str]:
    out = {}
    for path in sorted(SRC.rglob("*.py")):
        for name, kind, size in _units(path):
            limit = CLASS_LIMIT if kind == "class" else FUNCTION_LIMIT
            if size > limit:
                unit = "lines" if kind == "class" else "lines of code"
                out[f"{path.relative_to(SRC).as_posix()}:{name}"] = \
                    f"{kind} of {size} {unit} (limit {limit})"
    return out


def test_no_function_or_class_exceeds_its_limit_without_a_reason():
    found = _oversized()
    unexplained = {k: v for k, v in found.items() if k not in ALLOWED}
    assert not unexplained, ("split along a real seam, or add to ALLOWED with the reason: "
                             + "; ".join(f"{k}: {v}" for k, v in unexplained.items()))
    stale = sorted(set(ALLOWED) - set(found))
    assert not stale, f"within the limits now, remove from ALLOWED: {stale}"


@pytest.mark.parametrize(("text", "expected"), [
    # the docstring, comments and blank lines do not count; the def and the code do
    ('def f(a,\n      b):\n    """Doc.\n\n    more\n    """\n    # note\n\n    x = [1,\n'
     '         2]\n    return x\n', {"f": ("function", 5)}),
    ("class C:\n    '''Doc.'''\n\n    def m(self):\n        return 1\n",
     {"C": ("class", 5), "C.m": ("function", 2)}),
])
def test_the_counts(tmp_path, text, expected):
    path = tmp_path / "m.py"
    path.write_text(text)
    assert {name: (kind, size) for name, kind, size in _units(path)} == expected
