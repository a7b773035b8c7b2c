"""MkDocs hooks (mkdocs.yml ``hooks:``): the parts of the site generated from the code at build
time, so that they cannot drift from it.

A page asks for a generated part with a marker on a line of its own:

- ``<!-- generated: config -->``: every configuration table and key with its type, default and
  meaning (the defaults from :func:`config_rows`, the meanings from the commented complete
  configuration on the same page, which ``tests/experiments/test_experiments_defaults.py``
  checks against the code);
- ``<!-- generated: cli -->``: every command and option of ``rehabgp.cli.build_parser()``;
- ``<!-- generated: api PACKAGE -->``: mkdocstrings directives for every name of
  ``PACKAGE.__all__``, resolved where Python finds it at build time (modules can move; the page
  documents the public spelling), constants as a table of their values.

A key without a meaning, a marker that cannot be expanded or a public name documented twice is
logged as a warning, which fails ``mkdocs build --strict``.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import logging
import re
from pathlib import Path

from mkdocs.structure.files import File

log = logging.getLogger("mkdocs.hooks.rehabgp")

MARKER = re.compile(r"^<!-- generated: ([\w-]+)(?: ([\w.]+))? -->$", re.M)
#: written by another branch; until it exists the site shows this placeholder
PLACEHOLDERS = {"architecture.md": "# Architecture\n\nThis page is not written yet.\n"}


# ---------------------------------------------------------------- configuration reference


def config_rows() -> list[dict]:
    """The configuration layer as rows ``table, key, type, default, meaning``, in the
    documented order: :func:`rehabgp.experiments.describe_plan`, the enumeration of the typed
    plan whose declarations the code itself validates and defaults from."""
    from rehabgp.experiments import describe_plan

    return [{"table": k.table, "key": k.key, "type": k.type, "default": k.default,
             "meaning": k.meaning} for k in describe_plan()]


def _toml_value(value) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{}" if not value else "table"
    return repr(value)


_KEY_LINE = re.compile(r"^(#\s*)?(\[[\w.]+\]|[\w]+)\s*(=[^#]*|:)?\s*(#\s*)?(.*)$")


def config_meanings(toml_block: str) -> dict[tuple[str, str], str]:
    """``(table, key) -> meaning`` from the comments of the documented complete configuration.

    A key's comment continues on the following lines that hold only a comment; a commented-out
    key (``# key = ...  # meaning``) is a key without a default. A table's own comment is the
    meaning of ``(table, "")``.
    """
    meanings: dict[tuple[str, str], str] = {}
    table, current = "", None
    for line in toml_block.splitlines():
        stripped = line.strip()
        if not stripped:
            current = None
            continue
        m = _KEY_LINE.match(stripped)
        # a key (``key = ...``, ``# key = ...``, ``# key: ...``, ``# key  # ...``) or a table
        is_entry = m and not line.startswith(" ") and (
            m.group(3) or m.group(2).startswith("[") or (m.group(1) and m.group(4)))
        if is_entry:
            name = m.group(2)
            comment = (m.group(5) or "").strip() if (m.group(4) or m.group(3) == ":") else ""
            if name.startswith("["):
                sub = name.strip("[]")
                if not m.group(1):
                    table = sub
                parent, _, key = sub.rpartition(".")
                current = (parent, key) if m.group(1) or parent else (sub, "")
            else:
                current = (table, name)
            meanings[current] = comment
        elif stripped.startswith("#") and current is not None:
            meanings[current] = (meanings[current] + " " + stripped.lstrip("# ")).strip()
    return meanings


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def config_table(page_markdown: str) -> str:
    block = re.search(r"```toml\n(.*?)```", page_markdown, re.S)
    meanings = config_meanings(block.group(1)) if block else {}
    out, table = [], None
    for row in config_rows():
        if row["table"] != table:
            table = row["table"]
            out += ["", f"### `[{table}]` {{ #{table} }}", ""]
            about = meanings.get((table, "")) or meanings.get(tuple(table.rsplit(".", 1)))
            if about:
                out += [_cell(about), ""]
            out += ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
        meaning = meanings.get((row["table"], row["key"])) or row["meaning"]
        if not meaning and isinstance(row["default"], dict):
            meaning = meanings.get((f"{row['table']}.{row['key']}", ""))
        if not meaning:
            log.warning("configuration reference: [%s] %s has no meaning in the complete "
                        "configuration of the page", row["table"], row["key"])
            meaning = ""
        out.append(f"| `{row['key']}` | {_cell(row['type'])} | "
                   f"`{_cell(_toml_value(row['default']))}` | {_cell(meaning)} |")
    return "\n".join(out)


# ---------------------------------------------------------------- command-line reference


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _option_rows(parser: argparse.ArgumentParser) -> list[str]:
    formatter = parser._get_formatter()
    rows = ["| argument | default | meaning |", "| --- | --- | --- |"]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction | argparse._HelpAction):
            continue
        if action.option_strings:
            name = ", ".join(action.option_strings)
            if action.nargs != 0:
                name += " " + formatter._metavar_formatter(action, action.dest.upper())(1)[0]
        else:
            name = formatter._metavar_formatter(action, action.dest)(1)[0]
        default = action.default
        if action.required or default in (None, argparse.SUPPRESS) or action.nargs == 0:
            shown = "required" if action.required else ""
        else:
            shown = f"`{default}`"
        meaning = formatter._expand_help(action) if action.help else ""
        rows.append(f"| `{_cell(name)}` | {_cell(shown)} | {_cell(meaning)} |")
    return rows


def cli_reference() -> str:
    from rehabgp.cli import build_parser

    parser = build_parser()
    out = [parser.description or "", "", "```", parser.format_usage().strip(), "```", ""]
    for name, sub in _subcommands(parser).items():
        out += [f"## `rehabgp {name}`", "", sub.description or "", "", "```",
                sub.format_usage().strip(), "```", "", *_option_rows(sub), ""]
    return "\n".join(out)


# ---------------------------------------------------------------- Python API reference

_documented: dict[str, str] = {}


def _target(obj) -> str | None:
    """Where the object is defined (``module.qualname``), or None for a constant."""
    obj = getattr(obj, "py_func", obj)  # a numba dispatcher documents its Python function
    if inspect.isclass(obj) or inspect.isfunction(obj):
        return f"{obj.__module__}.{obj.__qualname__}"
    return None


def api_reference(package: str, page: str, docs: Path) -> str:
    module = importlib.import_module(package)
    pages = _api_pages(docs)
    names = getattr(module, "__all__", None)
    if not names:
        log.warning("API reference: %s has no __all__", package)
        return ""
    out, constants = [f"::: {package}", "    options:", "      members: false",
                      "      show_root_heading: false", ""], []
    for name in names:
        obj = getattr(module, name)
        target = _target(obj)
        if target is None:
            constants.append((name, obj))
            continue
        public = f"{package}.{name}"
        home = _home(target, name, obj, package, pages)
        if home is not None:  # a re-export of a package with its own page: documented there
            out += [f"`{public}` is [`{home}.{name}`]({pages[home]}#{home}.{name}).", ""]
            continue
        if target in _documented:
            if _documented[target] != page:
                log.warning("API reference: %s is documented on %s and %s", target,
                            _documented[target], page)
            continue  # already on this page, under the package that re-exports it
        _documented[target] = page
        out += [f"## `{public}` {{ #{public} }}", "", f"::: {target}", "    options:",
                "      show_root_heading: false", "      heading_level: 3", ""]
    if constants:
        out += ["## Constants", "", "| name | value |", "| --- | --- |"]
        for name, value in constants:
            text = repr(value)
            text = text if len(text) <= 120 else text[:117] + "..."
            out.append(f"| <span id=\"{package}.{name}\"></span>`{package}.{name}` | "
                       f"`{_cell(text)}` |")
    return "\n".join(out)


def _exporters(name: str, obj, package: str, pages: dict):
    """The other packages with an API page that export ``obj`` as ``name``."""
    for other in pages:
        if other != package and name in getattr(importlib.import_module(other), "__all__", ()) \
                and getattr(importlib.import_module(other), name) is obj:
            yield other


def _home(target: str, name: str, obj, package: str, pages: dict) -> str | None:
    """The unrelated public package (neither above nor below ``package``) with an API page
    that defines ``obj`` and exports it as ``name``, if any."""
    return next((other for other in _exporters(name, obj, package, pages)
                 if not package.startswith(other + ".") and
                 not other.startswith(package + ".") and target.startswith(other + ".")),
                None)


def _api_pages(docs: Path) -> dict[str, str]:
    """package -> the API page that documents it, from the pages' markers."""
    pages = {}
    for path in sorted((docs / "reference" / "api").glob("*.md")):
        for m in MARKER.finditer(path.read_text()):
            if m.group(1) == "api":
                pages.setdefault(m.group(2), path.name)
    return pages


def api_index(package: str, docs: Path) -> str:
    """The names of ``package.__all__`` with a link to the page that documents each."""
    module = importlib.import_module(package)
    pages = _api_pages(docs)
    out = ["| name | documented in | summary |", "| --- | --- | --- |"]
    for name in module.__all__:
        obj = getattr(module, name)
        home = next(_exporters(name, obj, package, pages), None)
        if home is None:
            out.append(f"| `{package}.{name}` | | `{_cell(repr(obj)[:80])}` |")
            continue
        doc = inspect.getdoc(getattr(obj, "py_func", obj)) if _target(obj) else None
        summary = doc.split("\n\n")[0].replace("\n", " ") if doc else ""
        out.append(f"| [`{package}.{name}`]({pages[home]}#{home}.{name}) | `{home}` | "
                   f"{_cell(summary)} |")
    return "\n".join(out)


# ---------------------------------------------------------------- mkdocs events


def on_pre_build(config):
    _documented.clear()  # mkdocs serve rebuilds in the same process


def on_files(files, config):
    docs = Path(config["docs_dir"])
    for name, content in PLACEHOLDERS.items():
        if not (docs / name).exists():
            log.info("%s does not exist yet: a placeholder page stands in", name)
            files.append(File.generated(config, name, content=content))
    return files


def on_page_markdown(markdown, page, config, files):
    # a sketch's fence (skipped by tests/test_docs.py) renders as Python
    markdown = re.sub(r"^```python fragment$", "```python", markdown, flags=re.M)
    _documented_on = page.file.src_uri

    def expand(m: re.Match) -> str:
        kind, arg = m.group(1), m.group(2)
        if kind == "config":
            return config_table(markdown)
        if kind == "cli":
            return cli_reference()
        if kind == "api" and arg:
            return api_reference(arg, _documented_on, Path(config["docs_dir"]))
        if kind == "api-index" and arg:
            return api_index(arg, Path(config["docs_dir"]))
        log.warning("%s: unknown marker %r", page.file.src_uri, m.group(0))
        return ""

    return MARKER.sub(expand, markdown)
