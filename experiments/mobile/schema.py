"""The scenario schema: pydantic models of the mobile scenario file (data only; unknown
keys, wrong types, inf and nan are errors). The arm schema is :mod:`cbfrrt.experiments.arm.schema`.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from cbfrrt.experiments.mobile import formations
from cbfrrt.experiments.schema_base import (
    Angle,
    Budget,
    Coord,
    Duration,
    Gain,
    Iterations,
    Length,
    Margin,
    Mix,
    PhysicsSpec,
    Pos,
    ScenarioName,
    Seed,
    Speed,
    StrictModel,
    Variance,
    Vec2,
    Velocity,
    Weight,
)
from cbfrrt.planning.geometry import Circle


class RobotSpec(StrictModel):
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
    model: Literal["wheeled", "light"] = "wheeled"  # MuJoCo robot model (docs/scenarios.md)


# The per-robot fields a group passes to each robot it generates.
ROBOT_FIELDS = ("kind", "goal_radius", "radius", "u_max", "speed", "omega_max", "unsafe_start",
                "max_iterations", "max_time_s", "model")
# The size fields of each pattern (the others must be left out).
PATTERN_FIELDS = {
    "antipodal-ring": ("center", "ring_radius", "phase"),
    "grid-swap": ("center", "spacing", "columns"),
    "random": ("region", "seed", "separation"),
}
REQUIRED = {"antipodal-ring": ("center", "ring_radius"), "grid-swap": ("center", "spacing"),
            "random": ("region",)}


class RobotGroupSpec(StrictModel):
    """A formation of ``count`` robots, generated on load and then checked like hand-written
    ``[[robots]]`` (after them, named ``<name>0``, ``<name>1``, ...). ``antipodal-ring``:
    evenly on a circle (``center``, ``ring_radius``, first at angle ``phase``), each to the
    opposite point; ``grid-swap``: a grid (``center``, ``spacing``, ``columns``, default
    the smallest square) filled row by row, each to its point reflection through the
    centre; ``random``: starts and goals drawn in ``region`` from ``seed``, at least ``2
    radius + separation`` apart and ``separation`` clear of the static circles. Each
    robot gets the group's robot fields (``kind`` ... ``model``, as in ``[[robots]]``);
    unicycles start facing their goals."""

    name: str = Field(default="robot", min_length=1, max_length=90, pattern=r"^[A-Za-z0-9_\-]+$")
    pattern: Literal["antipodal-ring", "grid-swap", "random"]
    count: Annotated[int, Field(ge=1, le=4096)]
    center: Vec2 | None = None  # ring and grid centre [m]
    ring_radius: Pos | None = None  # antipodal-ring [m]
    phase: Angle | None = None  # antipodal-ring: angle of the first robot [rad] (default 0)
    spacing: Pos | None = None  # grid-swap: distance between grid neighbours [m]
    columns: Annotated[int, Field(ge=1, le=4096)] | None = None  # grid-swap
    # random: xmin, xmax, ymin, ymax of the starts and goals
    region: Annotated[list[Coord], Field(min_length=4, max_length=4)] | None = None
    seed: Seed | None = None  # random: the layout's seed (default 0; not the run's seed)
    # random: extra gap [m] between the robots and to the circles (default 0.1)
    separation: Margin | None = None
    kind: Literal["single-integrator", "unicycle"] = "single-integrator"
    goal_radius: Length = 0.3
    radius: Length = 0.1  # body radius [m]
    u_max: Speed = 5.0
    speed: Speed = 1.0
    omega_max: Speed = 3.0
    unsafe_start: Literal["reject", "recover"] = "reject"
    max_iterations: Iterations | None = None
    max_time_s: Budget | None = None
    model: Literal["wheeled", "light"] = "wheeled"  # MuJoCo robot model of every robot

    @model_validator(mode="after")
    def _fields(self):
        allowed = PATTERN_FIELDS[self.pattern]
        for pat, names in PATTERN_FIELDS.items():
            for f in names:
                if f not in allowed and getattr(self, f) is not None:
                    raise ValueError(f"{f} is a field of pattern {pat!r}, not {self.pattern!r}")
        for f in REQUIRED[self.pattern]:
            if getattr(self, f) is None:
                raise ValueError(f"pattern {self.pattern!r} needs {f}")
        if self.region is not None and not (self.region[0] < self.region[1]
                                            and self.region[2] < self.region[3]):
            raise ValueError("region must be [xmin, xmax, ymin, ymax] with xmin < xmax, ymin < ymax")
        return self

    def layout(self, circles: list[Circle]):
        """``(starts (count, 2), goals (count, 2))``; ``ValueError`` for a layout whose robots
        overlap or that does not fit."""
        n, r = self.count, self.radius
        if self.pattern == "antipodal-ring":
            gap = 2.0 * self.ring_radius * math.sin(math.pi / n) if n > 1 else math.inf
            if gap <= 2.0 * r:
                raise ValueError(f"ring_radius: {n} robots of radius {r} overlap on a ring of "
                                 f"radius {self.ring_radius} (neighbours {gap:.3g} m apart <= {2 * r:.3g})")
            return formations.antipodal_ring(n, self.center, self.ring_radius, self.phase or 0.0)
        if self.pattern == "grid-swap":
            if n > 1 and self.spacing <= 2.0 * r:
                raise ValueError(f"spacing: robots of radius {r} overlap at spacing {self.spacing} "
                                 f"(needs > {2 * r:.3g})")
            return formations.grid_swap(n, self.center, self.spacing, self.columns)
        sep = 0.1 if self.separation is None else self.separation
        static = [c for c in circles if not np.any(c.velocity)]
        cc = np.array([c.center for c in static]).reshape(-1, 2)
        cr = np.array([c.radius + r for c in static])
        out = formations.random_layout(n, self.region, self.seed or 0, 2.0 * r + sep,
                                       (cc, cr), sep)
        if out is None:
            raise ValueError(f"region: cannot place {n} robots of radius {r} (separation "
                             f"{sep}) in {self.region} clear of each other and the circles")
        return out

    def robots(self, circles: list[Circle]) -> list[RobotSpec]:
        starts, goals = self.layout(circles)
        fields = {f: getattr(self, f) for f in ROBOT_FIELDS}
        out = []
        for i, (s, g) in enumerate(zip(starts.tolist(), goals.tolist(), strict=True)):
            if math.dist(s, g) <= self.goal_radius:
                raise ValueError(f"count: robot {self.name}{i} starts inside its goal region "
                                 f"(the {self.pattern} centre); choose another count or columns")
            yaw = math.atan2(g[1] - s[1], g[0] - s[0]) if self.kind == "unicycle" else 0.0
            out.append(RobotSpec(name=f"{self.name}{i}", start=s, goal=g, start_yaw=yaw, **fields))
        return out


class ObstacleSpec(StrictModel):
    center: Vec2
    radius: Pos
    velocity: Annotated[list[Velocity], Field(min_length=2, max_length=2)] = [0.0, 0.0]

    def circle(self) -> Circle:
        return Circle(np.array(self.center), self.radius, np.array(self.velocity))


class PlannerSpec(StrictModel):
    """Steering CBF-RRT parameters (see :class:`cbfrrt.planning.rrt.PlannerOptions`)."""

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
    # (as in the paper); "adaptive": the file order, and a robot that finds no plan (e.g.
    # hemmed in at its start by robots planned before it) moves to the front and every
    # robot is planned again, each robot at most once; or an explicit list of indices.
    priority_order: Literal["file", "random", "adaptive"] | list[Annotated[int, Field(ge=0)]] = "file"
    # With "adaptive": the iteration budget of a robot that has not moved to the front yet
    # (at most its own budget); one that finds no plan within it moves to the front, where
    # it plans with its whole budget.  A robot that cannot plan where it is then costs
    # this many iterations, not max_iterations.  None: the whole budget always.
    adaptive_iterations: Iterations | None = None
    # Stop a robot's planner once the QP at its only live vertex (e.g. its start, hemmed in
    # by robots planned before it) is infeasible: every later edge would be empty too, so
    # the tree and the outcome are those of the whole budget.  False: spend the budget.
    stop_dead_end: bool = False
    # What two robots' planned paths keep between them beyond their radii: "margin" (the
    # planner margin above) or "tracker" (the separation the closed loop keeps,
    # SimSpec.robot_separation: a planned pass closer than that cannot be followed, and a
    # replan sees the others with that separation alone, not with the margin on top).
    robot_separation: Literal["margin", "tracker"] = "margin"


class MPCSpec(StrictModel):
    """CBF-MPC tracking (``sim.tracker = "mpc"``, :class:`cbfrrt.control.mobile.mpc.CBFMPC`).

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
    # QP solver of the steps whose unconstrained minimiser is not feasible: "proxsuite",
    # "daqp", or "compiled" (control.mobile.mpc_qp: a dual active-set method run inside the
    # batched step's compiled call, ~30x cheaper than a ProxSuite call; DAQP classifies what
    # it does not solve). Every answer is polished on its active set, so the solvers agree
    # wherever they find the same active set; the default keeps the runs made with it.
    backend: Literal["proxsuite", "daqp", "compiled"] = "proxsuite"


class SimSpec(PhysicsSpec):
    """MuJoCo execution (closed loop)."""

    lookahead: Annotated[float, Field(gt=0, le=10.0)] = 0.1  # near-identity map offset [m]
    safety_margin: Margin = 0.02  # extra radius [m] in the execution-time safety filter
    # Gain of that filter's first-order disc barrier, h' >= -filter_k h [1/s] (the
    # planner's k, k1, k2 are the planner's own).
    filter_k: Gain = 1.0
    # The point that filter keeps clear: "chassis" (the centre; constrains v only, exact
    # among static circles) or "lookahead" (the look-ahead point, discs grown by
    # `lookahead`; constrains v and omega, so a robot can turn away from a circle that
    # approaches across its heading). With CBF-MPC tracking it is the MPC's last line.
    filter_point: Literal["chassis", "lookahead"] = "chassis"
    # Cap on the commanded turn rate [rad/s] (the safety filter's omega bound); default
    # the wheels' limit, 2 max_speed / track.
    omega_max: Annotated[float, Field(gt=0, le=1000.0)] | None = None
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
    video_width: Annotated[int, Field(ge=64, le=2560)] = 640
    video_height: Annotated[int, Field(ge=64, le=1600)] = 640
    # "plain": PointTracker / UnicycleTracker, safety filter against the circles only (no
    # robot-robot barriers); "mpc": CBF-MPC per robot (single-integrator robots), then the
    # safety filter against the circles and the other robots.
    tracker: Literal["plain", "mpc"] = "plain"
    mpc: MPCSpec = MPCSpec()

    def robot_separation(self) -> float:
        """The gap [m] beyond two robots' radii that the closed loop keeps between their
        centres: CBF-MPC, both look-ahead offsets and the robot margin (MPCSpec); plain
        tracking, the safety filter's margin."""
        if self.tracker == "mpc":
            return 2 * self.lookahead + self.mpc.robot_margin
        return self.safety_margin


class MobileScenario(StrictModel):
    """Mobile robots among circles in the plane."""

    type: Literal["mobile"] = "mobile"
    name: ScenarioName
    description: Annotated[str, Field(max_length=1000)] = ""
    seed: Seed = 0
    bounds: Annotated[list[Coord], Field(min_length=4, max_length=4)]  # xmin, xmax, ymin, ymax
    # Hand-written robots; after loading, also the robots of every [[robot_groups]] table
    # (appended in group order).
    robots: list[RobotSpec] = []
    obstacles: list[ObstacleSpec] = []
    robot_groups: list[RobotGroupSpec] = []  # formations (docs/scenarios.md)
    planner: PlannerSpec = PlannerSpec()
    sim: SimSpec = SimSpec()

    @model_validator(mode="after")
    def _geometry(self):
        xmin, xmax, ymin, ymax = self.bounds
        if not (xmin < xmax and ymin < ymax):
            raise ValueError("bounds must be [xmin, xmax, ymin, ymax] with xmin < xmax, ymin < ymax")
        where = self._expand_groups()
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
                raise ValueError(f"{where[i]}: radius {r.radius} does not fit the bounds")
            for what, p in (("start", r.start), ("goal", r.goal)):
                if not (xmin <= p[0] <= xmax and ymin <= p[1] <= ymax):
                    raise ValueError(f"{where[i]}.{what} {p} is outside the bounds {self.bounds}")
            for j, o in enumerate(self.obstacles):
                # Static obstacles only: a moving obstacle may pass over a goal and leave.
                d = math.dist(r.goal, o.center)
                if d <= o.radius + r.radius and not any(o.velocity):
                    raise ValueError(
                        f"{where[i]}.goal {r.goal} is inside obstacles[{j}] "
                        f"(centre distance {d:.3f} <= {o.radius + r.radius:.3f})"
                    )
                d = math.dist(r.start, o.center)
                if d <= o.radius + r.radius and r.unsafe_start == "reject":
                    raise ValueError(
                        f"{where[i]}.start {r.start} is inside obstacles[{j}] "
                        f"(centre distance {d:.3f} <= {o.radius + r.radius:.3f}); "
                        "set unsafe_start = \"recover\" to let the barrier drive it out"
                    )
        self._apart(where)
        return self

    def _expand_groups(self) -> list[str]:
        """Append the robots of every group to :attr:`robots` (the model is frozen: set
        once, here); returns each robot's place in the file for the error messages."""
        where = [f"robots[{i}] ({r.name})" for i, r in enumerate(self.robots)]
        robots = list(self.robots)
        for g, group in enumerate(self.robot_groups):
            try:
                made = group.robots(self.circles())
            except ValueError as err:
                raise ValueError(f"robot_groups[{g}].{err}") from None
            robots += made
            where += [f"robot_groups[{g}] ({r.name})" for r in made]
        if not robots:
            raise ValueError("no robots: give [[robots]] or [[robot_groups]]")
        object.__setattr__(self, "robots", robots)
        return where

    def _apart(self, where: list[str]) -> None:
        """Starts clear of each other, and goals clear of each other (body discs)."""
        if len(self.robots) < 2:
            return
        r = np.array([x.radius for x in self.robots])
        for what in ("start", "goal"):
            p = np.array([getattr(x, what) for x in self.robots], float)
            d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
            bad = np.argwhere(np.triu(d <= r[:, None] + r[None, :], 1))
            if len(bad):
                i, j = (int(v) for v in bad[0])
                raise ValueError(f"{where[i]}.{what} {getattr(self.robots[i], what)} overlaps "
                                 f"{where[j]}.{what} (centre distance {d[i, j]:.3f} <= "
                                 f"{r[i] + r[j]:.3f})")

    def circles(self) -> list[Circle]:
        return [o.circle() for o in self.obstacles]
