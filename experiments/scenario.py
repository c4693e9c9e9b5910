"""Scenario files: TOML, validated on load with pydantic (unknown keys are errors).

A scenario is loaded by name (``experiments/scenarios/<name>.toml``) or by path.
Any problem is raised as :class:`~experiments.errors.InputError` with one line
naming the file, the field and the reason.

The same validated object feeds the planner, the simulator, the recorder and the
plots: nothing downstream reads the TOML again.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from experiments.errors import InputError
from planning.geometry import Circle

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"

# Bounds of every physical quantity (README, "Scenario files"): values outside are input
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
# A scenario's name names its output folder (runs/<name>/...): a plain name, never a path.
ScenarioName = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._\-]{0,99}$")]
MAX_DEPTH = 16  # nesting of arrays and tables in a scenario file or an override


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class RobotSpec(_Model):
    """One mobile robot. Positions in metres, angles in radians."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    kind: Literal["single-integrator", "unicycle"]
    start: Vec2
    goal: Vec2
    start_yaw: Angle = 0.0
    goal_radius: Length = 0.3
    radius: Length = 0.1  # body radius [m]
    u_max: Speed = 5.0  # single integrator: |u_i| <= u_max [m/s]
    speed: Speed = 1.0  # unicycle: constant forward speed v [m/s]
    omega_max: Speed = 3.0  # unicycle: |omega| <= omega_max [rad/s]
    unsafe_start: Literal["reject", "recover"] = "reject"
    # Per-robot planning budget (default: the [planner] values), e.g. to starve one robot.
    max_iterations: Iterations | None = None
    max_time_s: Budget | None = None


class ObstacleSpec(_Model):
    center: Vec2
    radius: Pos
    velocity: Annotated[list[Velocity], Field(min_length=2, max_length=2)] = [0.0, 0.0]

    def circle(self) -> Circle:
        return Circle(np.array(self.center), self.radius, np.array(self.velocity))


class PlannerSpec(_Model):
    """Steering CBF-RRT parameters (see :class:`planning.rrt.PlannerOptions`)."""

    k: Gain = 1.0  # relative-degree-1 gain (single integrator)
    k1: Gain = 2.0  # exponential CBF gains (unicycle): h'' + k2 h' + k1 h >= 0
    k2: Gain = 4.0
    sigma2: Variance = 0.2  # variance of the goal-biased heading [rad^2]
    v_ref: Speed = 0.5  # reference speed [m/s] (single integrator)
    heading_gain: Gain = 2.0  # unicycle reference: omega_ref = sat(gain * heading error)
    n_sub: Annotated[int, Field(ge=1, le=100000)] = 100
    edge_duration: Duration = 2.0  # [s]
    vertex_sampling: Literal["uniform", "mixed"] = "mixed"
    eta_vs: Mix = 0.5
    fewest_children_tie: Literal["newest", "oldest", "random"] = "newest"
    state_sampling: Literal["goal-biased", "mixed"] = "goal-biased"
    eta_ss: Mix = 1.0
    max_iterations: Iterations = 5000
    max_time_s: Budget = 10.0
    margin: Margin = 0.05  # extra clearance [m] added to every obstacle radius when planning
    qp_backend: Literal["proxsuite", "daqp"] = "proxsuite"
    closed_form: bool = True  # exact closed forms (false: ProxSuite for every QP that needs one)
    # Prioritised planning (paper §3): robot order[i] sees the planned paths of order[:i].
    # "file": the order of [[robots]]; "random": a permutation drawn from the run's seed
    # (as in the paper); or an explicit list of robot indices.
    priority_order: Literal["file", "random"] | list[Annotated[int, Field(ge=0)]] = "file"


class MPCSpec(_Model):
    """CBF-MPC tracking (``sim.tracker = "mpc"``, :class:`control.mpc.CBFMPC`).

    The MPC moves each robot's look-ahead point as a single integrator; its output goes
    through the near-identity map and then the chassis-centre safety filter.

    Differences from the paper's eq. (13): the input is the 2-D velocity ``u_k`` itself
    (the paper's Gaussian-sampled heading ``theta`` inside the MPC model is dropped: the
    reference already carries the planned headings), and the terminal weight is ``P``
    (default ``Q``) where the paper's terminal term is unweighted (``P = I``).
    """

    horizon: Annotated[int, Field(ge=1, le=50)] = 3  # N (paper: 3)
    gamma: Annotated[float, Field(gt=0, le=1)] = 0.1  # DCBF decay: h_{k+1} >= (1 - gamma) h_k
    Q: Weight = 10.0  # stage position weight (times I)
    R: Weight = 0.1  # input weight on u - u_ref (times I)
    P: Weight | None = None  # terminal weight (default Q)
    # Box on the look-ahead point velocity [m/s]; default: the robot's u_max, lowered to the
    # largest box the wheels follow without saturating (so the MPC's prediction holds).
    u_max: Speed | None = None
    # Disc radii for the look-ahead point p_l (at distance l = sim.lookahead ahead of the
    # chassis centre): circles r_obs + r + l + margin, other robots' look-ahead points
    # r_i + r_j + 2 l + robot_margin; so h >= 0 for p_l keeps the chassis bodies apart.
    margin: Margin = 0.05  # [m]
    robot_margin: Margin = 0.05  # [m]
    # Reference time of the sub-nodes: "sim" (the plan's own time stamps, t + k dt, as the
    # paper's time-indexed sub-nodes: the robot stays in step with the moving obstacles the
    # plan avoided) or "governed" (the TimeGovernor of control.tracking: the reference waits
    # when the robot falls behind).
    reference_time: Literal["sim", "governed"] = "sim"
    # How the other robots are predicted over the horizon: "constant-velocity" from their
    # measured look-ahead point velocity (all robots decide simultaneously), or "horizon":
    # the other robots' own latest MPC predictions (robots decide in priority order, so the
    # ones before see this step's predictions, the ones after last step's, extended).
    robot_prediction: Literal["constant-velocity", "horizon"] = "constant-velocity"
    backend: Literal["proxsuite", "daqp"] = "proxsuite"


class PhysicsSpec(_Model):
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


class SimSpec(PhysicsSpec):
    """MuJoCo execution (closed loop)."""

    lookahead: Annotated[float, Field(gt=0, le=10.0)] = 0.1  # near-identity map offset [m]
    safety_margin: Margin = 0.02  # extra radius [m] in the execution-time safety filter
    # time allowed after the plan's end to reach the goal [s]
    extra_time_s: Annotated[float, Field(ge=0, le=3600.0)] = 5.0
    # Plain tracking of single-integrator plans: the look-ahead error [m] at which the
    # governed reference time stops (control.tracking.TimeGovernor). Smaller keeps the
    # reference closer to a robot held back by the safety filter; larger keeps robots on
    # their plans' schedule (what prioritised multi-robot plans rely on).
    governor_e_max: Annotated[float, Field(gt=0, le=10.0)] = 0.3
    # Bounded waiting: a robot that has not reached its goal and moved less than
    # `stall_distance` [m] in the last `replan_after_s` [s] (held by a moving circle that
    # covers its reference, or by another robot) is planned again from where it stands,
    # at the current time, at most `max_replans` times. 0 replans: never.
    replan_after_s: Annotated[float, Field(gt=0, le=3600.0)] = 2.0
    stall_distance: Length = 0.1
    max_replans: Annotated[int, Field(ge=0, le=100)] = 5
    video_width: Annotated[int, Field(ge=64, le=1920)] = 640
    video_height: Annotated[int, Field(ge=64, le=1080)] = 640
    # "plain": PointTracker / UnicycleTracker, safety filter against the circles only (no
    # robot-robot barriers); "mpc": CBF-MPC per robot (single-integrator robots), then the
    # safety filter against the circles and the other robots.
    tracker: Literal["plain", "mpc"] = "plain"
    mpc: MPCSpec = MPCSpec()



class MobileScenario(_Model):
    """Mobile robots among circles in the plane."""

    type: Literal["mobile"] = "mobile"
    name: ScenarioName
    description: Annotated[str, Field(max_length=1000)] = ""
    seed: Annotated[int, Field(ge=0)] = 0
    bounds: Annotated[list[Coord], Field(min_length=4, max_length=4)]  # xmin, xmax, ymin, ymax
    robots: Annotated[list[RobotSpec], Field(min_length=1)]
    obstacles: list[ObstacleSpec] = []
    planner: PlannerSpec = PlannerSpec()
    sim: SimSpec = SimSpec()

    @model_validator(mode="after")
    def _geometry(self):
        xmin, xmax, ymin, ymax = self.bounds
        if not (xmin < xmax and ymin < ymax):
            raise ValueError("bounds must be [xmin, xmax, ymin, ymax] with xmin < xmax, ymin < ymax")
        names = [r.name for r in self.robots]
        if len(set(names)) != len(names):
            raise ValueError(f"robot names must be unique: {names}")
        order = self.planner.priority_order
        if isinstance(order, list) and sorted(order) != list(range(len(self.robots))):
            raise ValueError(f"planner.priority_order {order} is not a permutation of the "
                             f"robot indices 0..{len(self.robots) - 1}")
        if self.sim.tracker == "mpc" and any(r.kind != "single-integrator" for r in self.robots):
            raise ValueError('sim.tracker = "mpc" needs single-integrator robots')
        for i, r in enumerate(self.robots):
            w = xmax - xmin
            if 2 * r.radius >= min(w, ymax - ymin):
                raise ValueError(f"robots[{i}] ({r.name}): radius {r.radius} does not fit the bounds")
            for what, p in (("start", r.start), ("goal", r.goal)):
                if not (xmin <= p[0] <= xmax and ymin <= p[1] <= ymax):
                    raise ValueError(f"robots[{i}].{what} {p} is outside the bounds {self.bounds}")
            for j, o in enumerate(self.obstacles):
                # Static obstacles only: a moving obstacle may pass over a goal and leave.
                d = math.dist(r.goal, o.center)
                if d <= o.radius + r.radius and not any(o.velocity):
                    raise ValueError(
                        f"robots[{i}].goal {r.goal} is inside obstacles[{j}] "
                        f"(centre distance {d:.3f} <= {o.radius + r.radius:.3f})"
                    )
                d = math.dist(r.start, o.center)
                if d <= o.radius + r.radius and r.unsafe_start == "reject":
                    raise ValueError(
                        f"robots[{i}].start {r.start} is inside obstacles[{j}] "
                        f"(centre distance {d:.3f} <= {o.radius + r.radius:.3f}); "
                        "set unsafe_start = \"recover\" to let the barrier drive it out"
                    )
        return self

    def circles(self) -> list[Circle]:
        return [o.circle() for o in self.obstacles]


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
    """Validate a scenario dict (already parsed TOML)."""
    kind = data.get("type", "mobile")
    try:
        if kind == "arm":
            from experiments.arm_scenario import ArmScenario

            return ArmScenario.model_validate(data)
        return MobileScenario.model_validate(data)
    except ValidationError as err:
        raise InputError(_format_error(source, err)) from None
    except ValueError as err:  # raised by geometry constructors
        raise InputError(f"{source}: {err}") from None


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
