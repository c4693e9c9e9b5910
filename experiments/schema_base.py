"""What the mobile and the arm scenario schemas share: the bounded quantities (values outside
are input errors, so that nothing overflows into a silently wrong run), the strict base
model and the ``[sim]`` physics periods.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

from cbfrrt.experiments.families.base import MAX_SEED

# Bounds of every physical quantity (docs/scenarios.md, "Field reference"): values outside are input
# errors, so that nothing overflows into a silently wrong run.
LIMIT = 1e6  # positions and obstacle radii [m]
Pos = Annotated[float, Field(gt=0, le=LIMIT)]
NonNeg = Annotated[float, Field(ge=0, le=LIMIT)]
Coord = Annotated[float, Field(ge=-LIMIT, le=LIMIT)]
Vec2 = Annotated[list[Coord], Field(min_length=2, max_length=2)]
Length = Annotated[float, Field(gt=0, le=1e3)]  # robot radius, goal radius [m]
Margin = Annotated[float, Field(ge=0, le=1e2)]  # extra clearance [m]
Speed = Annotated[float, Field(gt=0, le=1e3)]  # [m/s], [rad/s]
Velocity = Annotated[float, Field(ge=-1e3, le=1e3)]  # [m/s]
Gain = Annotated[float, Field(gt=0, le=1e6)]  # CBF and steering gains [1/s], [1/s^2]
Weight = Annotated[float, Field(ge=1e-6, le=1e6)]  # MPC cost weights
Duration = Annotated[float, Field(gt=0, le=1e3)]  # edge duration [s]
Budget = Annotated[float, Field(gt=0, le=86400)]  # planning time budget [s]
Iterations = Annotated[int, Field(ge=1, le=10_000_000)]
Angle = Annotated[float, Field(ge=-1e3, le=1e3)]  # [rad]
Variance = Annotated[float, Field(gt=0, le=1e3)]  # [rad^2]
Mix = Annotated[float, Field(ge=0, le=1e6)]  # sampling mixture weights
Seed = Annotated[int, Field(ge=0, le=MAX_SEED)]  # TOML's largest integer
# A scenario's name names its output folder (runs/<name>/...): a plain name, never a path.
ScenarioName = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._\-]{0,99}$")]


class StrictModel(BaseModel):
    """Unknown keys, loose types, inf and nan are errors; validated objects are frozen."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class PhysicsSpec(StrictModel):
    """Physics step and control period, shared by the mobile and the arm ``[sim]`` tables."""

    physics_dt: Annotated[float, Field(ge=1e-4, le=0.05)] = 0.002  # [s]
    control_dt: Annotated[float, Field(ge=1e-3, le=1.0)] = 0.02  # [s]

    @model_validator(mode="after")
    def _periods(self):
        if self.control_dt < self.physics_dt:
            raise ValueError(
                f"control_dt ({self.control_dt}) is shorter than physics_dt ({self.physics_dt})"
            )
        return self
