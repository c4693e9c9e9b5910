"""Robot families, registered by the scenario ``type`` they serve.

A family module is imported on first use: it brings its robot's planner and simulator
(MuJoCo), which loading a scenario of another type, or the CLI before it has checked
``MUJOCO_GL``, must not import.
"""

from __future__ import annotations

import importlib

from experiments.families.base import Family

REGISTRY: dict[str, str] = {
    "mobile": "experiments.families.mobile:MobileFamily",
    "arm": "experiments.families.arm:ArmFamily",
}
DEFAULT_TYPE = "mobile"
_loaded: dict[str, Family] = {}


def for_type(scenario_type) -> Family:
    """The family of a scenario ``type``; an unknown one gets the default family, whose
    schema then reports the bad ``type``."""
    key = scenario_type if isinstance(scenario_type, str) and scenario_type in REGISTRY \
        else DEFAULT_TYPE
    if key not in _loaded:
        module, name = REGISTRY[key].split(":")
        _loaded[key] = getattr(importlib.import_module(module), name)()
    return _loaded[key]


def family_for(scn) -> Family:
    """The family of a validated scenario."""
    return for_type(scn.type)
