"""The configuration reference, generated from the schema so it cannot drift.

Each field's meaning is its entry in the class docstring (Google style, ``name: text`` or
``a, b: text``, continued on more-indented lines) or else the trailing ``# ...`` comment on its
line in the dataclass source (comment lines above a field are section headings). ``dvlo4d config --reference``
prints the Markdown; docs/CONFIG.md embeds it between markers (``dvlo4d config --update-reference
docs/CONFIG.md``) and a test checks they agree.
"""

from __future__ import annotations

import dataclasses
import inspect
import io
import re
import tokenize
from typing import Any

from dvlo4d.config import Config

BEGIN = "<!-- config-reference:begin -->"
END = "<!-- config-reference:end -->"


_DOC_ENTRY = re.compile(r"^(\s*)([a-z_][a-z0-9_]*(?:, [a-z_][a-z0-9_]*)*): (.*)$")


def _docstring_entries(cls: type) -> dict[str, str]:
    """{field name: text} of the ``name: text`` entries of the class docstring."""
    out: dict[str, str] = {}
    names: list[str] = []
    indent = -1
    for line in (inspect.getdoc(cls) or "").splitlines():
        m = _DOC_ENTRY.match(line)
        if m:
            indent, names = len(m.group(1)), m.group(2).split(", ")
            for n in names:
                out[n] = m.group(3).strip()
        elif names and line.strip() and len(line) - len(line.lstrip()) > indent:
            for n in names:
                out[n] += " " + line.strip()
        else:
            names = []
    return out


def _field_comments(cls: type) -> dict[str, str]:
    """{field name: its comment} from the class source."""
    source = inspect.getsource(cls)
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    lines = source.splitlines()
    out: dict[str, str] = {}
    for f in dataclasses.fields(cls):
        for lineno, line in enumerate(lines, 1):
            stripped = line.strip()
            if stripped.startswith(f"{f.name}:"):
                out[f.name] = comments.get(lineno, "")
                break
    return out


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def _type_name(tp: Any) -> str:
    return tp if isinstance(tp, str) else getattr(tp, "__name__", str(tp))


def reference_rows(cls: type = Config, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(key, type, default, meaning) for every leaf of the schema."""
    rows = []
    comments = {**_field_comments(cls), **{k: v for k, v in _docstring_entries(cls).items() if v}}
    hints = {f.name: f.type for f in dataclasses.fields(cls)}
    for f in dataclasses.fields(cls):
        default = _default(f)
        if dataclasses.is_dataclass(default):
            rows.extend(reference_rows(type(default), f"{prefix}{f.name}."))
            continue
        rows.append((f"{prefix}{f.name}", _type_name(hints[f.name]), repr(default), comments.get(f.name, "")))
    return rows


def reference_markdown() -> str:
    """The Markdown table of every config key."""
    lines = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for key, tp, default, meaning in reference_rows():
        lines.append(f"| `{key}` | `{tp}` | `{default}` | {meaning.replace('|', '/')} |")
    return "\n".join(lines)


def embed_in(text: str, block: str, begin: str = BEGIN, end: str = END) -> str:
    """``text`` with the part between the ``begin`` and ``end`` markers replaced by ``block``."""
    head, sep1, rest = text.partition(begin)
    _, sep2, tail = rest.partition(end)
    if not (sep1 and sep2):
        raise ValueError(f"markers {begin} / {end} not found")
    return f"{head}{begin}\n{block}\n{end}{tail}"
