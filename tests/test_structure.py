"""The package structure: layers import one way (experiments -> sim -> control -> planning),
no import cycles between modules, no private names imported across modules, the robot
families side by side (``<layer>/mobile/`` and ``<layer>/arm/``, neither importing the
other), and no module that sets an environment variable when it is imported."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("planning", "control", "sim", "experiments")  # bottom to top


def _modules() -> dict[str, ast.Module]:
    out = {}
    for top in LAYERS:
        for f in sorted((ROOT / top).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out["cbfrrt." + name] = ast.parse(f.read_text(encoding="utf-8"), str(f))
    return out


MODULES = _modules()


def _imports(tree: ast.Module):
    """(imported module, imported names) for every import in ``tree``, at any depth."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module, [a.name for a in node.names]


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if len(parts) < 2 or parts[0] != "cbfrrt" or parts[1] not in LAYERS:
        return None
    return LAYERS.index(parts[1])


def test_no_module_imports_a_layer_above_its_own():
    upward = [(m, target) for m, tree in MODULES.items() for target, _ in _imports(tree)
              if _layer(target) is not None and _layer(target) > _layer(m)]
    assert upward == []


FAMILIES = ("mobile", "arm")


def _family(module: str) -> str | None:
    parts = module.split(".")
    return parts[2] if len(parts) > 3 and parts[2] in FAMILIES else None


def test_each_robot_family_has_its_own_folder_and_imports_no_other_family():
    crossing = [(m, target) for m, tree in MODULES.items() for target, _ in _imports(tree)
                if _family(m) and _family(target) and _family(m) != _family(target)]
    assert crossing == []
    # no family-named module outside its folder (``sim/arm_sim.py`` beside ``sim/mobile/``)
    stray = [m for m in MODULES if _family(m) is None
             and any(m.rsplit(".", 1)[-1].startswith(f + "_") for f in FAMILIES)]
    assert stray == []


def test_no_private_name_is_imported_across_modules():
    private = [(m, target, n) for m, tree in MODULES.items() for target, names in _imports(tree)
               if target.startswith("cbfrrt.") for n in names
               if n.startswith("_") and not n.startswith("__")]
    assert private == []


def _resolve(target: str, names: list[str]) -> set[str]:
    """The project modules an import statement loads (``from pkg import mod`` loads mod)."""
    found = {target} & MODULES.keys()
    found |= {f"{target}.{n}" for n in names} & MODULES.keys()
    return found


def test_no_import_cycles_at_module_level():
    """Top-level imports only: an import inside a function is how a cycle is legitimately
    broken, and runs after both modules are loaded."""
    graph = {m: set() for m in MODULES}
    for m, tree in MODULES.items():
        for node in tree.body:
            if isinstance(node, ast.Import):
                for a in node.names:
                    graph[m] |= {a.name} & MODULES.keys()
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                graph[m] |= _resolve(node.module, [a.name for a in node.names])
    for m in graph:
        graph[m].discard(m)
    state: dict[str, int] = {}
    cycles = []

    def visit(m, stack):
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n, stack + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def _sets_environment(node: ast.AST) -> bool:
    """``os.environ[...] = ...``, ``os.environ.setdefault/update(...)``, ``os.putenv``."""
    if isinstance(node, ast.Assign):
        return any(isinstance(t, ast.Subscript) and ast.unparse(t.value) == "os.environ"
                   for t in node.targets)
    if isinstance(node, ast.Expr) and isinstance(node.value, ast.Call):
        f = ast.unparse(node.value.func)
        return f in ("os.environ.setdefault", "os.environ.update", "os.putenv")
    return False


def test_no_module_sets_environment_variables_when_imported():
    """The CLI and the public entry points set ``MUJOCO_GL`` before MuJoCo loads; importing
    a module changes nothing."""
    offenders = [m for m, tree in MODULES.items()
                 if any(_sets_environment(node) for node in tree.body)]
    assert offenders == []


def test_planning_and_control_do_no_io():
    """The computing layers open no files and print nothing (``docs/design.md``)."""
    bad = []
    for m, tree in MODULES.items():
        if _layer(m) > LAYERS.index("control"):
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and ast.unparse(node.func) in ("open", "print"):
                bad.append((m, node.lineno, ast.unparse(node.func)))
    assert bad == []


def test_importing_every_module_leaves_the_environment_alone():
    """In a fresh process with ``MUJOCO_GL`` unset, importing every module of the package
    leaves it unset, and every other variable as the dependencies left it (proxsuite sets
    one of OpenMP's when imported)."""
    import os
    import subprocess
    import sys

    code = ("import importlib, os, sys\n"
            "import proxsuite, mujoco, dm_control.mjcf, pinocchio, numba, rerun\n"
            "before = dict(os.environ)\n"
            f"for m in {sorted(MODULES)!r}:\n"
            "    importlib.import_module(m)\n"
            "changed = sorted(k for k in set(before) | set(os.environ)\n"
            "                 if before.get(k) != os.environ.get(k))\n"
            "print(changed)\n")
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "[]"
    assert "MUJOCO_GL" not in env


def _functions():
    for m, tree in MODULES.items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield m, node


def _parameters(fn: ast.FunctionDef) -> int:
    a = fn.args
    n = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + bool(a.vararg) + bool(a.kwarg)
    return n - bool(a.args and a.args[0].arg in ("self", "cls"))


def test_no_function_is_over_80_lines():
    long = [(m, f.name, f.end_lineno - f.lineno + 1) for m, f in _functions()
            if f.end_lineno - f.lineno + 1 > 80]
    assert long == []


def test_no_function_takes_more_than_12_parameters():
    """Kernels take a few bundles (NamedTuples built by the objects owning the data), not
    dozens of positional arrays."""
    many = [(m, f.name, _parameters(f)) for m, f in _functions() if _parameters(f) > 12]
    assert many == []


def test_no_module_docstring_is_over_40_lines():
    """Derivations live in docs/derivations.md, not in module docstrings."""
    long = [(m, len(d.splitlines())) for m, tree in MODULES.items()
            if (d := ast.get_docstring(tree)) and len(d.splitlines()) > 40]
    assert long == []
