"""Robot families, registered by the scenario ``type`` they serve.

A family module is imported on first use: it brings its robot's planner and simulator
(MuJoCo), which loading a scenario of another type, or the CLI before it has checked
``MUJOCO_GL``, must not import. Before the first import :func:`cbfrrt.sim.video.ensure_gl` sets
``MUJOCO_GL`` to a value MuJoCo and dm_control accept (the CLI has set it already; from
Python this is where it is set).
"""

from __future__ import annotations

import importlib

from cbfrrt.experiments.errors import ArgumentTypeError
from cbfrrt.experiments.families.base import Family

REGISTRY: dict[str, str] = {
    "mobile": "cbfrrt.experiments.families.mobile:MobileFamily",
    "arm": "cbfrrt.experiments.families.arm:ArmFamily",
}
DEFAULT_TYPE = "mobile"
_loaded: dict[str, Family] = {}


def for_type(scenario_type) -> Family:
    """The family of a scenario ``type``; an unknown one gets the default family, whose
    schema then reports the bad ``type``."""
    key = scenario_type if isinstance(scenario_type, str) and scenario_type in REGISTRY \
        else DEFAULT_TYPE
    if key not in _loaded:
        from cbfrrt.sim.video import ensure_gl

        ensure_gl()
        module, name = REGISTRY[key].split(":")
        _loaded[key] = getattr(importlib.import_module(module), name)()
    return _loaded[key]


def family_for(scn) -> Family:
    """The family of a validated scenario; anything else is a TypeError."""
    kind = getattr(scn, "type", None)
    if not isinstance(kind, str) or kind not in REGISTRY:
        raise ArgumentTypeError(f"scn must be a scenario (from cbfrrt.experiments.scenario.load), "
                                f"got {type(scn).__name__}")
    family = for_type(kind)
    family.check_scenario(scn)
    return family
