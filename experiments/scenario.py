"""Scenario files: TOML, validated on load (unknown keys are errors).

A scenario is loaded by name (``experiments/scenarios/<name>.toml``) or by path.
Any problem is raised as :class:`~cbfrrt.experiments.errors.InputError` with one line
naming the file, the field and the reason. The schema checks the data
(:mod:`cbfrrt.experiments.mobile.schema`, :mod:`cbfrrt.experiments.arm.schema`); the robot family then
checks what needs a robot model (:meth:`cbfrrt.experiments.families.base.Family.validate`).
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from pathlib import Path

from pydantic import ValidationError

from cbfrrt.experiments import families
from cbfrrt.experiments.errors import ArgumentError, ArgumentTypeError, InputError

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
MAX_DEPTH = 16  # nesting of arrays and tables in a scenario file or an override


def _format_error(path: str, err: ValidationError) -> str:
    e = err.errors()[0]
    loc = ".".join(str(p) if not isinstance(p, int) else f"[{p}]" for p in e["loc"]).replace(".[", "[")
    msg = " ".join(str(e["msg"]).split())
    if e["type"] == "extra_forbidden":
        msg = "unknown key"
    elif e["type"] == "string_pattern_mismatch" and e["loc"][-1:] == ("name",):
        msg = ("must be a plain name (letters, digits, '.', '_', '-', starting with a letter "
               "or digit, at most 100 characters), not a path")
    where = f"{loc}: " if loc else ""
    more = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    return f"{path}: {where}{msg}{more}"


def resolve(name_or_path: str | os.PathLike) -> Path:
    """Path of a scenario given by name or by path: a bare name (no ``/``, not ending in
    ``.toml``) is always a bundled scenario, even when a file or folder of that name is in
    the current folder; anything else, and any ``os.PathLike``, is a path."""
    if isinstance(name_or_path, os.PathLike) and isinstance(os.fspath(name_or_path), str):
        return _scenario_file(Path(name_or_path), os.fspath(name_or_path))
    if not isinstance(name_or_path, str):
        raise ArgumentTypeError(f"name_or_path must be a scenario name or a path (str or "
                                f"os.PathLike), got {type(name_or_path).__name__}")
    if "\0" in name_or_path:
        raise InputError("scenario: the name contains a NUL byte")
    if not name_or_path.strip():
        raise InputError(f"scenario: empty name; known: {', '.join(available())}")
    if name_or_path.lower().endswith(".toml") or "/" in name_or_path:
        return _scenario_file(Path(name_or_path), name_or_path)
    cand = SCENARIO_DIR / f"{name_or_path}.toml"
    if not _is_file(cand):
        hint = f" (for the file, give a path: ./{name_or_path})" \
            if _is_file(Path(name_or_path)) else ""
        raise InputError(
            f"unknown scenario {name_or_path!r}; known: {', '.join(available())}{hint}"
        )
    return cand


def _scenario_file(p: Path, given: str) -> Path:
    if "\0" in given:
        raise InputError("scenario: the path contains a NUL byte")
    if not _is_file(p):
        raise InputError(f"{given}: no such scenario file")
    return p


def _is_file(p: Path) -> bool:
    try:
        return p.is_file()
    except OSError:  # a name too long for the file system
        return False


def available() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def parse(data: dict, source: str = "<scenario>"):
    """Validate a scenario dict (already parsed TOML): the schema of its family (by
    ``type``, default ``"mobile"``), then the family's checks against its robot model."""
    if not isinstance(data, dict):
        raise ArgumentTypeError(f"data must be a dict (parsed TOML), got {type(data).__name__}")
    family = families.for_type(data.get("type", families.DEFAULT_TYPE))
    try:
        scn = family.schema.model_validate(data)
        family.validate(scn)
    except ValidationError as err:
        raise InputError(_format_error(source, err)) from None
    except InputError:
        raise
    except ValueError as err:  # raised by geometry constructors and the family's checks
        raise InputError(f"{source}: {err}") from None
    return scn


def parse_value(text: str, what: str):
    """One TOML value (``2``, ``"x"``, ``[1, 2]``), or ``text`` itself when it is one bare
    word (``mpc``); text that parses as more than one value (a line break followed by a
    table or another key) is an error, never cut short."""
    try:
        doc = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        if any(c in text for c in "\n\r\0"):
            raise InputError(f"{what}: the value must be one TOML value on one line (no "
                             "line break or NUL)") from None
        return text
    except RecursionError:
        raise InputError(f"{what}: nested more than {MAX_DEPTH} levels deep") from None
    if set(doc) != {"v"}:
        raise InputError(f"{what}: the value must be one TOML value, got more "
                         f"({_one_line(text)!r})")
    value = doc["v"]
    if _depth(value) > MAX_DEPTH:
        raise InputError(f"{what}: nested more than {MAX_DEPTH} levels deep")
    if _drops_text(text.strip(), value):
        raise InputError(f"{what}: the value must be one TOML value on one line, with no "
                         f"comment ({_one_line(text)!r})")
    return value


def _strings(value) -> list[str]:
    if isinstance(value, str):
        return [value]
    items = value.values() if isinstance(value, dict) else value if isinstance(value, list) else []
    return [s for v in items for s in _strings(v)]


def _drops_text(body: str, value) -> bool:
    """Whether TOML read ``body`` as ``value`` but dropped some of it (a comment, or what
    follows a line break): a string must end with its quote; anything else is one line
    and holds ``#`` only inside its strings."""
    if isinstance(value, str) and body[:1] in "\"'":
        return body[-1:] != body[:1]
    if "\n" in body or "\r" in body:
        return True
    return "#" in body and not any("#" in s for s in _strings(value))


def _one_line(text: str, limit: int = 60) -> str:
    flat = " ".join(text.split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


def parse_overrides(items: list[str] | None) -> dict:
    """``--set planner.k=2`` pairs as ``{"planner.k": 2}``; values parsed as TOML."""
    if items is None:
        return {}
    if not isinstance(items, (list, tuple)) or not all(isinstance(i, str) for i in items):
        raise ArgumentTypeError("items must be a list of 'KEY=VALUE' strings")
    out = {}
    for item in items:
        if "=" not in item:
            raise InputError(f"--set {item!r}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        key = key.strip()
        if not key or any(not part.strip() for part in key.split(".")):
            raise InputError(f"--set {item!r}: expected KEY=VALUE with a dotted KEY")
        out[key] = parse_value(value, f"--set {key}")
    return out


def _depth(x, level: int = 0) -> int:
    """Nesting depth of lists and dicts, stopping once past :data:`MAX_DEPTH`."""
    if level > MAX_DEPTH or not isinstance(x, (list, dict)):
        return level
    children = x.values() if isinstance(x, dict) else x
    return max((_depth(c, level + 1) for c in children), default=level + 1)


def load(name_or_path: str | os.PathLike, overrides: Mapping | None = None):
    """Load, override (dotted keys, e.g. ``{"planner.k": 2.0}``) and validate a scenario.

    ``name_or_path``: a bundled scenario's name, or a path (``str`` with a ``/`` or ending
    in ``.toml``, or any ``os.PathLike``). A wrong type is a ``TypeError``; a bad file or
    value an :class:`~cbfrrt.experiments.errors.InputError` (one line).
    """
    path = resolve(name_or_path)
    overrides = _check_overrides(overrides)
    return parse(apply_overrides(read(path), overrides), str(path))


def apply_overrides(data: dict, overrides: Mapping | None) -> dict:
    """``data`` (a parsed scenario file) with the dotted-key ``overrides`` set in place."""
    for key, value in _check_overrides(overrides).items():
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"override {key}: {part} is not a table")
        node[parts[-1]] = value
    return data


def _check_overrides(overrides) -> dict:
    if overrides is None:
        return {}
    if not isinstance(overrides, Mapping):
        raise ArgumentTypeError(f"overrides must be a dict of dotted keys to values (e.g. "
                                f'{{"planner.k": 2.0}}), got {type(overrides).__name__}')
    for key in overrides:
        if not isinstance(key, str):
            raise ArgumentTypeError(f"overrides: keys must be str, got {key!r}")
        if not key.strip() or any(not part.strip() for part in key.split(".")):
            raise ArgumentError(f"overrides: {key!r} is not a dotted key (e.g. planner.k)")
        if _depth(overrides[key]) > MAX_DEPTH:
            raise ArgumentError(f"overrides: {key}: nested more than {MAX_DEPTH} levels deep")
    return dict(overrides)


def read(path: Path) -> dict:
    """The TOML file at ``path``, read as UTF-8 (as TOML requires, whatever the locale)."""
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{path}: malformed TOML: {err}") from None
    except RecursionError:
        raise InputError(f"{path}: nested more than {MAX_DEPTH} levels deep") from None
    if _depth(data) > MAX_DEPTH:
        raise InputError(f"{path}: nested more than {MAX_DEPTH} levels deep")
    return data
