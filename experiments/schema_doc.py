"""The scenario field reference (``docs/scenarios.md``), generated from the schema.

Every table, field, type, default and bound comes from the pydantic models of
:mod:`cbfrrt.experiments.mobile.schema` (mobile robots) and :mod:`cbfrrt.experiments.arm.schema`
(arms); a field's description is the comment beside it or above it in the source, and a
table's text is its model's docstring. So the reference cannot drift from the schema:
``tests/test_docs.py`` checks that the committed page is what this module writes.

``python -m cbfrrt.experiments.schema_doc`` prints the reference;
``python -m cbfrrt.experiments.schema_doc --write docs/scenarios.md`` rewrites the page
below its marker line (the hand-written introduction above it is kept).
"""

from __future__ import annotations

import argparse
import inspect
import io
import re
import sys
import tokenize
import types
import typing
from pathlib import Path

import annotated_types as at
from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from cbfrrt.experiments.arm import schema as arm_scenario
from cbfrrt.experiments.mobile import schema

MARKER = ("<!-- Generated below by `python -m cbfrrt.experiments.schema_doc --write "
          "docs/scenarios.md`: do not edit by hand. -->")
COMMAND = "python -m cbfrrt.experiments.schema_doc --write docs/scenarios.md"

ROOTS = (
    ("Mobile robots", schema.MobileScenario,
     'A file without `type`, or with `type = "mobile"`.'),
    ("Arms", arm_scenario.ArmScenario, 'A file with `type = "arm"`.'),
)


# ----------------------------------------------------------------- numbers and types
def _num(x) -> str:
    """A bound or default as a short literal: 1e6, 0.002, 9223372036854775807."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return repr(x)
    if isinstance(x, int):
        return str(x)
    short = f"{x:.0e}"
    if x != 0 and (abs(x) >= 1e3 or abs(x) < 1e-3) and float(short) == x:
        mant, exp = short.split("e")
        return f"{mant}e{int(exp)}"
    return repr(x)


def _interval(meta) -> str:
    lo = hi = None
    lo_open = hi_open = False
    for m in meta:
        if isinstance(m, at.Gt):
            lo, lo_open = m.gt, True
        elif isinstance(m, at.Ge):
            lo = m.ge
        elif isinstance(m, at.Lt):
            hi, hi_open = m.lt, True
        elif isinstance(m, at.Le):
            hi = m.le
    if lo is None and hi is None:
        return ""
    if hi is None:
        return f"{'>' if lo_open else '≥'} {_num(lo)}"
    if lo is None:
        return f"{'<' if hi_open else '≤'} {_num(hi)}"
    return f"{'(' if lo_open else '['}{_num(lo)}, {_num(hi)}{')' if hi_open else ']'}"


def _length(meta, unit: str = "items") -> str:
    lo = next((m.min_length for m in meta if isinstance(m, at.MinLen)), None)
    hi = next((m.max_length for m in meta if isinstance(m, at.MaxLen)), None)
    if lo is not None and lo == hi:
        return f"exactly {lo} {unit}"
    if lo is not None and hi is not None:
        return f"{lo} to {hi} {unit}"
    if lo is not None:
        return f"at least {lo} {unit if lo > 1 else unit[:-1]}"
    if hi is not None:
        return f"at most {hi} {unit}"
    return ""


def _pattern(meta) -> str:
    for m in meta:
        p = getattr(m, "pattern", None)
        if p:
            return f"matches `{p}`"
    return ""


def _bounds(meta, unit: str = "items") -> list[str]:
    return [b for b in (_interval(meta), _length(meta, unit), _pattern(meta)) if b]


def _split(annotation):
    """(bare type, its constraints) of a possibly ``Annotated`` type."""
    if typing.get_origin(annotation) is typing.Annotated:
        base, *extra = typing.get_args(annotation)
        meta = []
        for e in extra:
            meta.extend(getattr(e, "metadata", None) or [e])
        return base, meta
    return annotation, []


def _type(annotation, meta=()) -> tuple[str, list[str]]:
    """Markdown for a type and the list of its bounds (items' bounds included)."""
    base, inner = _split(annotation)
    meta = [*meta, *inner]
    origin = typing.get_origin(base)
    if origin in (typing.Union, types.UnionType):
        parts = [_type(a) for a in typing.get_args(base) if a is not type(None)]
        text = " or ".join(p[0] for p in parts)
        if type(None) in typing.get_args(base):
            text += " (optional)"
        return text, [*_bounds(meta), *(b for p in parts for b in p[1])]
    if origin is typing.Literal:
        return "one of " + ", ".join(f"`{_toml(v)}`" for v in typing.get_args(base)), []
    if origin is list:
        (item,) = typing.get_args(base)
        text, item_bounds = _type(item)
        return f"list of {text}", [*_bounds(meta), *(f"each {b}" for b in item_bounds)]
    if origin is dict:
        k, v = typing.get_args(base)
        (kt, _), (vt, vb) = _type(k), _type(v)
        return f"table of {kt} → {vt}", [*_bounds(meta), *(f"each value {b}" for b in vb)]
    if isinstance(base, type) and issubclass(base, BaseModel):
        return "table", []
    name = {bool: "boolean", int: "integer", float: "float", str: "string"}.get(
        base, getattr(base, "__name__", str(base)))
    return name, _bounds(meta, "characters" if base is str else "items")


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (int, float)):
        return _num(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"
    return repr(v)


# ----------------------------------------------------------------- comments in the source
def _comments(model: type[BaseModel]) -> dict[str, str]:
    """Field name -> the comment beside its line, after the comment block above it."""
    out: dict[str, str] = {}
    for cls in reversed(model.__mro__):
        if not (isinstance(cls, type) and issubclass(cls, BaseModel)) or cls is BaseModel:
            continue
        try:
            source = inspect.getsource(cls)
        except (OSError, TypeError):
            continue
        lines = source.splitlines()
        beside: dict[int, str] = {}
        for tok in tokenize.generate_tokens(io.StringIO(source).readline):
            if tok.type == tokenize.COMMENT:
                beside[tok.start[0]] = tok.string.lstrip("#").strip()
        for no, line in enumerate(lines, 1):
            m = re.match(r"    ([A-Za-z_]\w*)\s*:", line)
            if not m or m.group(1) not in cls.__annotations__:
                continue
            above = []
            j = no - 1
            while j >= 1 and lines[j - 1].strip().startswith("#"):
                above.insert(0, beside[j])
                j -= 1
            own = beside.get(no) if not line.strip().startswith("#") else None
            text = " ".join([*above, *([own] if own else [])])
            if text:
                out[m.group(1)] = text
    return out


# ----------------------------------------------------------------- the tables
def _markdown(text: str) -> str:
    """A docstring's reST roles and literals as Markdown code."""
    return re.sub(r":\w+:`([^`]+)`", r"`\1`", text).replace("``", "`")


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _default(field) -> str:
    if field.is_required():
        return "required"
    d = field.default
    if d is PydanticUndefined:
        return "—"
    if isinstance(d, BaseModel):
        return "(table)"
    if d is None:
        return "none"
    return f"`{_toml(d)}`"


def field_tables(model: type[BaseModel], path: str, array: bool) -> list[tuple[str, type, bool]]:
    """This model's table and, depth first, the tables it holds."""
    out = [(path, model, array)]
    for name, field in model.model_fields.items():
        base, _ = _split(field.annotation)
        sub = f"{path}.{name}" if path else name
        if typing.get_origin(base) in (typing.Union, types.UnionType):  # an optional table
            models = [a for a in typing.get_args(base)
                      if isinstance(a, type) and issubclass(a, BaseModel)]
            base = models[0] if len(models) == 1 else base
        if isinstance(base, type) and issubclass(base, BaseModel):
            out += field_tables(base, sub, False)
        elif typing.get_origin(base) is list:
            (item,) = typing.get_args(base)
            if isinstance(item, type) and issubclass(item, BaseModel):
                out += field_tables(item, sub, True)
    return out


def _table(path: str, model: type[BaseModel], array: bool, level: int) -> str:
    title = "top level" if not path else (f"[[{path}]]" if array else f"[{path}]")
    head = f"{'#' * level} `{title}`" if path else f"{'#' * level} Top level"
    doc = inspect.cleandoc(model.__doc__) if model.__doc__ and model.__doc__ != (
        BaseModel.__doc__) and "__doc__" in vars(model) else ""
    notes = _comments(model)
    rows = ["| field | type | default | bounds | meaning |", "|---|---|---|---|---|"]
    for name, field in model.model_fields.items():
        text, bounds = _type(field.annotation, field.metadata)
        base, _ = _split(field.annotation)
        if isinstance(base, type) and issubclass(base, BaseModel):
            text = f"table `[{path + '.' if path else ''}{name}]`"
        elif text.startswith("list of table"):
            text = f"array of tables `[[{path + '.' if path else ''}{name}]]`"
        rows.append("| " + " | ".join(_cell(c) for c in (
            f"`{name}`", text, _default(field), "; ".join(bounds) or "—",
            notes.get(name, ""))) + " |")
    parts = [head, f"Model: `{model.__module__}.{model.__qualname__}`."]
    if doc:
        parts.append(_markdown(doc))
    parts.append("\n".join(rows))
    return "\n\n".join(parts)


def reference() -> str:
    """The generated part of ``docs/scenarios.md`` (Markdown, ending in one newline)."""
    parts = []
    for title, root, what in ROOTS:
        parts.append(f"### {title}\n\n{what}")
        parts += [_table(p, m, a, 4) for p, m, a in field_tables(root, "", False)]
    return "\n\n".join(parts) + "\n"


def render(page: str) -> str:
    """``page`` with everything after its marker line replaced by :func:`reference`."""
    if MARKER not in page:
        raise ValueError(f"the page has no marker line {MARKER!r}")
    return page.split(MARKER, 1)[0] + MARKER + "\n\n" + reference()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cbfrrt.experiments.schema_doc",
                                description=__doc__.splitlines()[0])
    p.add_argument("--write", metavar="PAGE", type=Path,
                   help="rewrite PAGE (docs/scenarios.md) below its marker line")
    args = p.parse_args(argv)
    if args.write is None:
        sys.stdout.write(reference())
        return 0
    page = args.write.read_text(encoding="utf-8")
    args.write.write_text(render(page), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
