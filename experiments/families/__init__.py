"""Robot families, registered by the scenario ``type`` they serve."""

from __future__ import annotations

from experiments.families.arm import ArmFamily
from experiments.families.base import Family
from experiments.families.mobile import MobileFamily

FAMILIES: dict[str, Family] = {f.type: f for f in (MobileFamily(), ArmFamily())}


def for_type(scenario_type) -> Family:
    """The family of a scenario ``type``; an unknown one gets the default family, whose
    schema then reports the bad ``type``."""
    return FAMILIES.get(scenario_type, FAMILIES["mobile"]) if isinstance(
        scenario_type, str) else FAMILIES["mobile"]


def family_for(scn) -> Family:
    """The family of a validated scenario."""
    return FAMILIES[scn.type]
