"""``params.yaml`` written from :mod:`ml.config`: every default with the comments beside it.

``ml/config.py`` is the one source of the knobs, their defaults and what they mean;
``params.yaml`` is its rendering (``python tools/write_params.py`` writes it, and a test checks
that the committed file is exactly what :func:`render_defaults` gives). A field's comment is the
run of full-line comments directly above it plus the comment at the end of its statement; a
section's heading is the first line of its class docstring.
"""

from __future__ import annotations

import ast
import inspect
import io
import tokenize

import yaml

from ml import config

HEADER = ("# objreg parameters: one section per flow/stage, validated by ml/config.py (unknown keys and\n"
          "# wrong types are errors naming the key). CPU-sized defaults; paper settings noted beside them.\n"
          "# Written by `python tools/write_params.py` from ml/config.py: edit that file, not this one.\n")
INLINE_MAX = 60  # a longer single comment goes above its key, not beside it


def render_defaults(source: str | None = None) -> str:
    """The text of ``params.yaml`` for :class:`ml.config.Params`' defaults.

    ``source``: the text of ``ml/config.py`` the comments are read from (default: the module's
    own source). Output: YAML that :func:`ml.config.parse_params` reads back as ``Params()``."""
    source = inspect.getsource(config) if source is None else source
    comments = _line_comments(source)
    fields, headings = _field_comments(source, comments)
    defaults = config.Params()
    out = [HEADER]
    for name in config.Params.model_fields:
        section = getattr(defaults, name)
        cls = type(section).__name__
        out.append(f"{name}:  # {headings.get(cls, '')}".rstrip())
        for key, value in section.model_dump().items():
            out.extend(_key_lines(key, value, fields.get((cls, key), [])))
        out.append("")
    return "\n".join(out)


def _key_lines(key: str, value: object, comment: list[str]) -> list[str]:
    dumped = yaml.safe_dump({key: value}, default_flow_style=True, width=1000).strip()
    dumped = dumped[1:-1] if dumped.startswith("{") else dumped  # {key: value} -> key: value
    if len(comment) == 1 and len(comment[0]) <= INLINE_MAX:
        return [f"  {dumped}  # {comment[0]}"]
    return [*(f"  # {line}" for line in comment), f"  {dumped}"]


def _line_comments(source: str) -> dict[int, tuple[str, bool]]:
    """Line number -> (comment text, whether the line holds nothing but the comment)."""
    found = {}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            alone = not token.line[:token.start[1]].strip()
            found[token.start[0]] = (token.string[1:].strip(), alone)
    return found


def _field_comments(source: str, comments: dict[int, tuple[str, bool]]
                    ) -> tuple[dict[tuple[str, str], list[str]], dict[str, str]]:
    """((class, field) -> comment lines, class -> its docstring's first line)."""
    fields: dict[tuple[str, str], list[str]] = {}
    headings: dict[str, str] = {}
    for node in ast.parse(source).body:
        if not isinstance(node, ast.ClassDef):
            continue
        headings[node.name] = (ast.get_docstring(node) or "").split("\n", 1)[0]
        for item in node.body:
            if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                above = []
                line = item.lineno - 1
                while line in comments and comments[line][1]:
                    above.insert(0, comments[line][0])
                    line -= 1
                beside = [comments[n][0] for n in range(item.lineno, item.end_lineno + 1)
                          if n in comments and not comments[n][1]]
                fields[(node.name, item.target.id)] = above + beside
    return fields, headings
