"""OMPL baselines on the scenes CBF-RRT plans: geometric RRT / RRT-Connect (point robot,
arms) and the control RRT (unicycle), with the planner's own geometry for validity, the
same time budget and seeded from the bench seed. Scenarios they do not fit (moving
circles, several robots) are skipped with the reason (:func:`not_applicable`). What each
planner's path guarantees and how it is checked: docs/performance.md ("OMPL baselines").
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from cbfrrt.experiments import families
from cbfrrt.experiments.errors import InputError

PLANNERS = ("rrt", "rrtconnect", "kinodynamic")
LABELS = {"rrt": "ompl-rrt", "rrtconnect": "ompl-rrtconnect", "kinodynamic": "ompl-kino-rrt"}
GUARANTEES = {
    "rrt": "geometric: collision-free at the checking resolution; not dynamically feasible",
    "rrtconnect": "geometric: collision-free at the checking resolution; not dynamically "
                  "feasible",
    "kinodynamic": "dynamically feasible for the unicycle model; collision-free at the "
                   "propagation step",
    "cbf-rrt": "dynamically feasible for the model by construction; h >= 0 at every sub-node",
}


def _solve_timed(ss, planner, time_limit: float):
    """Set ``planner`` on the OMPL SimpleSetup ``ss``, solve; ``(status, wall s, exact)``."""
    ss.setPlanner(planner)
    ss.setup()
    t0 = time.perf_counter()
    status = ss.solve(float(time_limit))
    return status, time.perf_counter() - t0, bool(ss.haveExactSolutionPath())


def ompl_available() -> bool:
    try:
        import ompl.base  # noqa: F401
    except ImportError:
        return False
    return True


def ompl_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("ompl")
    except metadata.PackageNotFoundError:
        return "not installed"


def _require_ompl():
    if not ompl_available():
        raise InputError("the OMPL baselines need the ompl package: pip install .[baselines]")
    import ompl.util as ou

    ou.setLogLevel(ou.LOG_NONE)


@dataclass
class BaselineResult:
    planner: str
    success: bool
    plan_time_s: float
    tree_nodes: int
    path: np.ndarray  # (K, d): planner states (x, y[, th]) or active joints
    path_length: float | None
    status: str
    path_valid: bool | None = None  # every path state passes the validity checker
    min_clearance: float | None = None  # along the path [m], see the problem classes
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- applicability


def _joint_space(scn) -> bool:
    """An arm planned in joint space (else robots of some ``kind`` in the plane)."""
    return families.family_for(scn).joint_space


def fits_kind(scn, planner: str) -> bool:
    """Whether ``planner`` is a baseline for this robot kind at all (geometric: point robot
    and arms; kinodynamic: unicycle), whatever else makes it skip the scenario."""
    if _joint_space(scn):
        return planner != "kinodynamic"
    kinds = {r.kind for r in scn.robots}
    return ("unicycle" in kinds) if planner == "kinodynamic" else ("single-integrator" in kinds)


def not_applicable(scn, planner: str) -> str | None:
    """``None`` if ``planner`` runs on ``scn``, else the reason it is skipped."""
    if planner not in PLANNERS:
        raise InputError(f"unknown baseline {planner!r}; choose from {', '.join(PLANNERS)}")
    if _joint_space(scn):
        if planner == "kinodynamic":
            return "kinodynamic baseline is for the unicycle only"
        return None
    if len(scn.robots) != 1:
        return "multi-robot scenario (CBF-RRT plans it with prioritised time-stamped paths)"
    if any(np.any(np.asarray(c.velocity)) for c in scn.circles()):
        return "moving obstacles (the OMPL planners here plan in space, not space-time)"
    kind = scn.robots[0].kind
    if planner == "kinodynamic" and kind != "unicycle":
        return "kinodynamic baseline is for the unicycle only"
    if planner != "kinodynamic" and kind != "single-integrator":
        return "geometric baselines are for the point robot and the arms"
    return None


# --------------------------------------------------------------------------- geometry


class DiscScene:
    """Inflated circles (radii ``r + robot.radius + margin``) and bounds of a mobile scene."""

    def __init__(self, scn, robot, start_xy=None):
        from cbfrrt.experiments.mobile.plan import circle_discs

        discs = circle_discs(scn, robot)
        self.centers = discs.centers.copy()
        self.radii = discs.radii.copy()
        self.lo = np.array([scn.bounds[0], scn.bounds[2]], float)
        self.hi = np.array([scn.bounds[1], scn.bounds[3]], float)
        # A start inside a circle: that circle only needs distance >= the start's.
        self.floor = self.radii.copy()
        if start_xy is not None:
            d = np.hypot(*(np.asarray(start_xy, float) - self.centers).T)
            self.floor = np.minimum(self.radii, d)
        self._c = [(float(c[0]), float(c[1]), float(f) ** 2)
                   for c, f in zip(self.centers, self.floor, strict=True)]
        self._box = (float(self.lo[0]), float(self.hi[0]), float(self.lo[1]), float(self.hi[1]))

    def valid(self, x: float, y: float) -> bool:
        x0, x1, y0, y1 = self._box
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            return False
        for cx, cy, f2 in self._c:
            dx, dy = x - cx, y - cy
            if dx * dx + dy * dy < f2:
                return False
        return True

    def polyline_clearance(self, P: np.ndarray) -> float:
        """Exact smallest ``dist(segment, centre) - inflated radius`` over the polyline [m]."""
        P = np.asarray(P, float)[:, :2]
        if len(self.radii) == 0:
            return math.inf
        if len(P) == 1:
            return float((np.hypot(*(P[0] - self.centers).T) - self.radii).min())
        a, b = P[:-1, None, :], P[1:, None, :]
        ab = b - a
        L2 = np.maximum(np.einsum("sij,sij->si", ab, ab), 1e-300)
        s = np.clip(np.einsum("sij,sij->si", self.centers[None] - a, ab) / L2, 0.0, 1.0)
        closest = a + s[..., None] * ab
        d = np.linalg.norm(closest - self.centers[None], axis=-1) - self.radii[None]
        return float(d.min())


def _polyline_length(P: np.ndarray) -> float:
    P = np.asarray(P, float)
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum()) if len(P) > 1 else 0.0


def _bounds(lo, hi):
    import ompl.base as ob

    b = ob.RealVectorBounds(len(lo))
    for i, (a, c) in enumerate(zip(lo, hi, strict=True)):
        b.setLow(i, float(a))
        b.setHigh(i, float(c))
    return b


def _time_limit(scn, robot=None) -> float:
    if robot is not None and robot.max_time_s is not None:
        return float(robot.max_time_s)
    return float(scn.planner.max_time_s)


# --------------------------------------------------------------------------- geometric


def _geometric(space, n, valid, start, goal, goal_radius, step, planner, time_limit):
    """Plan with ``ompl.geometric`` on a real-vector space; returns (result fields)."""
    import ompl.base as ob
    import ompl.geometric as og

    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(lambda s: valid([s[i] for i in range(n)]))
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(min(1.0, step / space.getMaximumExtent()))
    s0, g0 = space.allocState(), space.allocState()
    for i in range(n):
        s0[i], g0[i] = float(start[i]), float(goal[i])
    ss.setStartAndGoalStates(s0, g0, float(goal_radius))
    pl = og.RRT(si) if planner == "rrt" else og.RRTConnect(si)
    status, dt, exact = _solve_timed(ss, pl, time_limit)
    path = np.zeros((0, n))
    if exact:
        p = ss.getSolutionPath()
        path = np.array([[p.getState(k)[i] for i in range(n)] for k in range(p.getStateCount())])
    pd = ob.PlannerData(si)
    ss.getPlannerData(pd)
    return exact, dt, int(pd.numVertices()), path, str(status), {"range": pl.getRange()}


def _mobile_geometric(scn, planner, seed, time_limit):
    import ompl.base as ob
    import ompl.util as ou

    robot = scn.robots[0]
    scene = DiscScene(scn, robot)
    ou.RNG.setSeed(int(seed) + 1)
    space = ob.RealVectorStateSpace(2)
    space.setBounds(_bounds(scene.lo, scene.hi))
    p = scn.planner
    step = p.v_ref * p.edge_duration / p.n_sub
    ok, dt, nodes, path, status, info = _geometric(
        space, 2, lambda q: scene.valid(q[0], q[1]), robot.start, robot.goal,
        robot.goal_radius, step, planner, time_limit)
    res = BaselineResult(planner, ok, dt, nodes, path, _polyline_length(path) if ok else None,
                         status, info={**info, "check_step": step})
    if ok:
        res.path_valid = all(scene.valid(x, y) for x, y in path)
        res.min_clearance = scene.polyline_clearance(path)  # exact, between states too
    return res


class ArmProblem:
    """Joint-space validity of an arm scenario from the planner's capsule-sphere barrier."""

    def __init__(self, scn):
        from cbfrrt.experiments.arm.plan import build_barrier, ik_goal
        from cbfrrt.sim.arm.model import robot_model

        arm = robot_model(scn.robot)
        self.dofs = scn.active_dofs
        spheres = scn.spheres()
        q_start = scn.full_q(scn.start)
        if scn.ee_goal is not None:
            ik = ik_goal(scn, spheres)
            if not ik.converged:
                raise InputError(f"{scn.name}: IK for ee_goal did not converge")
            q_goal = ik.q
        else:
            q_goal = scn.full_q(scn.goal)
        _, self.caps = build_barrier(scn, spheres, q_start)
        self.has_spheres = bool(spheres)
        self.margin = float(scn.planner.margin)
        self.start = q_start[self.dofs]
        self.goal = q_goal[self.dofs]
        self.lo = arm.lower[self.dofs]
        self.hi = arm.upper[self.dofs]
        self.n = len(self.dofs)

    def clearance(self, Q) -> np.ndarray:
        """Smallest capsule-sphere surface clearance [m] per configuration ``(K,)``."""
        Q = np.asarray(Q, float).reshape(-1, self.n)
        if not self.has_spheres:
            return np.full(len(Q), np.inf)
        return self.caps.clearance_batch(Q).min(axis=1)

    def valid(self, q) -> bool:
        q = np.asarray(q, float)
        if np.any(q < self.lo) or np.any(q > self.hi):
            return False
        return bool(self.clearance(q)[0] >= self.margin)


def _arm_geometric(scn, planner, seed, time_limit):
    import ompl.base as ob
    import ompl.util as ou

    prob = ArmProblem(scn)
    ou.RNG.setSeed(int(seed) + 1)
    space = ob.RealVectorStateSpace(prob.n)
    space.setBounds(_bounds(prob.lo, prob.hi))
    p = scn.planner
    step = p.speed * p.edge_duration / p.n_sub
    ok, dt, nodes, path, status, info = _geometric(
        space, prob.n, prob.valid, prob.start, prob.goal, scn.goal_radius, step, planner,
        time_limit)
    res = BaselineResult(planner, ok, dt, nodes, path, _polyline_length(path) if ok else None,
                         status, info={**info, "check_step": step})
    if ok:
        res.path_valid = all(prob.valid(q) for q in path)
        # Clearance on the path densified at the checking step (what OMPL verified).
        dense = _densify(path, step)
        res.min_clearance = float(prob.clearance(dense).min())
    return res


def _densify(P: np.ndarray, step: float) -> np.ndarray:
    out = [P[:1]]
    for a, b in zip(P[:-1], P[1:], strict=True):
        k = max(1, math.ceil(np.linalg.norm(b - a) / step))
        s = np.linspace(0.0, 1.0, k + 1)[1:, None]
        out.append(a + s * (b - a))
    return np.concatenate(out)


# --------------------------------------------------------------------------- kinodynamic


def unicycle_arc(x: float, y: float, th: float, v: float, w: float, dt: float):
    """Exact solution of ``x' = v cos th, y' = v sin th, th' = w`` over ``dt``."""
    if abs(w * dt) < 1e-9:
        c, s = math.cos(th + 0.5 * w * dt), math.sin(th + 0.5 * w * dt)
        return x + v * dt * c, y + v * dt * s, th + w * dt
    th1 = th + w * dt
    return (x + v / w * (math.sin(th1) - math.sin(th)),
            y - v / w * (math.cos(th1) - math.cos(th)), th1)


def _kinodynamic(scn, seed, time_limit):
    import ompl.base as ob
    import ompl.control as oc
    import ompl.util as ou

    robot = scn.robots[0]
    scene = DiscScene(scn, robot, start_xy=robot.start)
    ou.RNG.setSeed(int(seed) + 1)
    space = ob.SE2StateSpace()
    space.setBounds(_bounds(scene.lo, scene.hi))
    cspace = oc.RealVectorControlSpace(space, 1)
    cspace.setBounds(_bounds([-robot.omega_max], [robot.omega_max]))
    ss = oc.SimpleSetup(cspace)
    v = float(robot.speed)

    def propagate(s, c, duration, out):
        x, y, th = unicycle_arc(s.getX(), s.getY(), s.getYaw(), v, c[0], duration)
        out.setX(x)
        out.setY(y)
        out.setYaw(math.remainder(th, 2.0 * math.pi))

    ss.setStateValidityChecker(lambda s: scene.valid(s.getX(), s.getY()))
    ss.setStatePropagator(propagate)
    si = ss.getSpaceInformation()
    p = scn.planner
    dt_step = p.edge_duration / p.n_sub
    si.setPropagationStepSize(dt_step)
    si.setMinMaxControlDuration(max(1, p.n_sub // 10), p.n_sub)
    gx, gy = (float(g) for g in robot.goal)

    class _Goal(ob.GoalRegion):
        def distanceGoal(self, s):
            return math.hypot(s.getX() - gx, s.getY() - gy)

    goal = _Goal(si)
    goal.setThreshold(float(robot.goal_radius))
    s0 = space.allocState()
    s0.setX(float(robot.start[0]))
    s0.setY(float(robot.start[1]))
    s0.setYaw(float(robot.start_yaw))
    ss.setStartState(s0)
    ss.setGoal(goal)
    pl = oc.RRT(si)
    status, dt, exact = _solve_timed(ss, pl, time_limit)
    return _kinodynamic_result(scn, robot, scene, ss, pl, (status, dt, exact), dt_step)


def _kinodynamic_result(scn, robot, scene, ss, pl, solved, dt_step: float):
    """The control RRT's answer: its path at every propagation step, checked."""
    import ompl.base as ob

    status, dt, exact = solved
    si = ss.getSpaceInformation()
    path = np.zeros((0, 3))
    info = {"propagation_step_s": dt_step, "goal_bias": pl.getGoalBias()}
    if exact:
        pc = ss.getSolutionPath()
        info["controls"] = int(pc.getControlCount())
        info["duration_s"] = float(sum(pc.getControlDurations()))
        pc.interpolate()  # the states at every propagation step
        path = np.array([[st.getX(), st.getY(), st.getYaw()]
                         for st in (pc.getState(k) for k in range(pc.getStateCount()))])
    pd = ob.PlannerData(si)
    ss.getPlannerData(pd)
    res = BaselineResult("kinodynamic", exact, dt, int(pd.numVertices()), path,
                         _polyline_length(path[:, :2]) if exact else None, str(status),
                         info=info)
    if exact:
        res.path_valid = all(scene.valid(x, y) for x, y, _ in path)
        hard = DiscScene(scn, robot)  # without the start relaxation
        res.min_clearance = float(min(
            (np.hypot(*(path[:, :2] - c).T) - r).min()
            for c, r in zip(hard.centers, hard.radii, strict=True)
        )) if len(hard.radii) else math.inf
    return res


# --------------------------------------------------------------------------- entry points


def plan(scn, planner: str, seed: int, time_limit: float | None = None) -> BaselineResult:
    """Plan ``scn`` with one OMPL baseline (see the module docstring); deterministic in ``seed``."""
    reason = not_applicable(scn, planner)
    if reason is not None:
        raise InputError(f"{scn.name}: baseline {planner} does not apply: {reason}")
    _require_ompl()
    if _joint_space(scn):
        limit = float(scn.planner.max_time_s) if time_limit is None else float(time_limit)
        return _arm_geometric(scn, planner, seed, limit)
    robot = scn.robots[0]
    limit = _time_limit(scn, robot) if time_limit is None else float(time_limit)
    if planner == "kinodynamic":
        return _kinodynamic(scn, seed, limit)
    return _mobile_geometric(scn, planner, seed, limit)


def record(scn, planner: str, seed: int, time_limit: float | None = None) -> dict:
    """One bench record (the keys of :func:`cbfrrt.experiments.bench.planner.plan_record` that apply)."""
    r = plan(scn, planner, seed, time_limit)
    return {
        "seed": int(seed),
        "success": r.success,
        "plan_time_s": r.plan_time_s,
        "tree_nodes": r.tree_nodes,
        "qp_solves": 0,
        "qp_time_s": 0.0,
        "qp_infeasible": 0,
        "qp_not_converged": 0,
        "path_length": r.path_length,
        "path_states": int(len(r.path)),
        "path_valid": r.path_valid,
        "min_clearance": r.min_clearance,
        "status": r.status,
        "info": r.info,
    }


def parse_planners(text: str | None) -> list[str]:
    """``"rrt,rrtconnect,kinodynamic"`` -> names (``"all"`` = every planner)."""
    names: list[str] = []
    for part in (text or "").split(","):
        part = part.strip().lower()
        if not part:
            continue
        if part == "all":
            names += [p for p in PLANNERS if p not in names]
            continue
        if part not in PLANNERS:
            raise InputError(f"--baselines: unknown planner {part!r}; choose from "
                             f"{', '.join(PLANNERS)} (or all)")
        if part not in names:
            names.append(part)
    return names
