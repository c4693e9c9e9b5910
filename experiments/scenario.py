"""Scenario files: TOML, validated on load (unknown keys are errors).

A scenario is loaded by name (``experiments/scenarios/<name>.toml``) or by path.
Any problem is raised as :class:`~experiments.errors.InputError` with one line
naming the file, the field and the reason. The schema checks the data
(:mod:`experiments.schema`, :mod:`experiments.arm_scenario`); the robot family then
checks what needs a robot model (:meth:`experiments.families.base.Family.validate`).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from pydantic import ValidationError

from experiments import families
from experiments.errors import InputError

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


def resolve(name_or_path: str) -> Path:
    """Path of a scenario given by name or by path."""
    if "\0" in name_or_path:
        raise InputError("scenario: the name contains a NUL byte")
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or "/" in name_or_path:
        if not p.is_file():
            raise InputError(f"{name_or_path}: no such scenario file")
        return p
    cand = SCENARIO_DIR / f"{name_or_path}.toml"
    if not cand.is_file():
        raise InputError(
            f"unknown scenario {name_or_path!r}; known: {', '.join(available())}"
        )
    return cand


def available() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def parse(data: dict, source: str = "<scenario>"):
    """Validate a scenario dict (already parsed TOML): the schema of its family (by
    ``type``, default ``"mobile"``), then the family's checks against its robot model."""
    family = families.for_type(data.get("type", families.DEFAULT_TYPE))
    try:
        scn = family.schema.model_validate(data)
        family.validate(scn)
    except ValidationError as err:
        raise InputError(_format_error(source, err)) from None
    except ValueError as err:  # raised by geometry constructors and the family's checks
        raise InputError(f"{source}: {err}") from None
    return scn


def parse_value(text: str, what: str):
    """A TOML value (``2``, ``"x"``, ``[1, 2]``), or ``text`` itself when it is not one."""
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    except RecursionError:
        raise InputError(f"{what}: nested more than {MAX_DEPTH} levels deep") from None
    if _depth(value) > MAX_DEPTH:
        raise InputError(f"{what}: nested more than {MAX_DEPTH} levels deep")
    return value


def parse_overrides(items: list[str] | None) -> dict:
    """``--set planner.k=2`` pairs as ``{"planner.k": 2}``; values parsed as TOML."""
    out = {}
    for item in items or []:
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


def load(name_or_path: str, overrides: dict | None = None):
    """Load, override (dotted keys, e.g. ``{"planner.k": 2.0}``) and validate a scenario."""
    path = resolve(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{path}: malformed TOML: {err}") from None
    except RecursionError:
        raise InputError(f"{path}: nested more than {MAX_DEPTH} levels deep") from None
    if _depth(data) > MAX_DEPTH:
        raise InputError(f"{path}: nested more than {MAX_DEPTH} levels deep")
    for key, value in (overrides or {}).items():
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"override {key}: {part} is not a table")
        node[parts[-1]] = value
    return parse(data, str(path))
