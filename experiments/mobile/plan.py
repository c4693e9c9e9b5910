"""Wiring a mobile scenario into planners: one per robot, planned in priority order.

Robot ``order[0]`` plans among the circles; robot ``order[i]`` plans among the
circles and the time-stamped planned paths of the robots before it, each a moving
disc of radius ``r_i + r_j`` (paper §3, "prioritize robot").  A robot whose plan
fails is reported; the robots after it do not see it (it has no path to follow; in
execution it stays at its start, where the MPC and the safety filter of the other
robots see it as a disc).

The order comes from ``planner.priority_order`` (:func:`priority_order`): the file
order, an explicit list, ``"random"``, a permutation drawn from the run's seed (the
paper draws it at random), or ``"adaptive"`` (:func:`plan_prioritised`: a robot that
finds no plan moves to the front and all are planned again).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cbfrrt.experiments.errors import InputError
from cbfrrt.experiments.mobile.schema import MobileScenario, RobotSpec
from cbfrrt.planning.cbf.barriers import Barrier, BarrierStack, BoxBarrier
from cbfrrt.planning.cbf.safety_filter import SafetyFilter
from cbfrrt.planning.dynamics import ConstantSpeedUnicycle, SingleIntegrator
from cbfrrt.planning.mobile.barriers import DiscBarrier, UnicycleBoxECBF, UnicycleDiscECBF
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscUnion, PathDiscs, path_buckets
from cbfrrt.planning.rrt import PlannerOptions, PlanResult, SteeringCBFRRT


@dataclass
class RobotPlan:
    spec: RobotSpec
    result: PlanResult
    barrier: Barrier  # what this robot planned against (circles + earlier robots)
    circle_barrier: Barrier  # circles only: the same for every tracker and check
    start_safe: bool
    x_init: np.ndarray
    priority: int = -1  # rank in the planning order (0 plans first)


def planner_options(scn: MobileScenario, robot: RobotSpec) -> PlannerOptions:
    over = {"goal_radius": robot.goal_radius}
    if robot.max_iterations is not None:
        over["max_iterations"] = robot.max_iterations
    if robot.max_time_s is not None:
        over["max_time_s"] = robot.max_time_s
    return PlannerOptions.from_spec(scn.planner, **over)


def initial_state(robot: RobotSpec) -> np.ndarray:
    if robot.kind == "unicycle":
        return np.array([*robot.start, robot.start_yaw], float)
    return np.array(robot.start, float)


def model_for(scn: MobileScenario, robot: RobotSpec):
    if robot.kind == "unicycle":
        return ConstantSpeedUnicycle(robot.speed, scn.planner.heading_gain, robot.omega_max)
    return SingleIntegrator(2, scn.planner.v_ref)


def barrier_for(scn: MobileScenario, robot: RobotSpec, discs) -> Barrier:
    """Circle (or disc-set) barriers plus the state bounds, for the robot's model."""
    lo = np.array([scn.bounds[0], scn.bounds[2]])
    hi = np.array([scn.bounds[1], scn.bounds[3]])
    p = scn.planner
    if robot.kind == "unicycle":
        return BarrierStack([
            UnicycleDiscECBF(discs, robot.speed, p.k1, p.k2),
            UnicycleBoxECBF(lo, hi, robot.speed, p.k1, p.k2),
        ])
    return BarrierStack([DiscBarrier(discs, p.k), BoxBarrier(lo, hi, p.k, names=["x", "y"])])


def input_bounds(robot: RobotSpec) -> tuple[np.ndarray, np.ndarray]:
    if robot.kind == "unicycle":
        return np.array([-robot.omega_max]), np.array([robot.omega_max])
    return np.full(2, -robot.u_max), np.full(2, robot.u_max)


def circle_discs(scn: MobileScenario, robot: RobotSpec) -> ConstantVelocityDiscs:
    return ConstantVelocityDiscs.from_circles(scn.circles(),
                                              inflate=robot.radius + scn.planner.margin)


def make_planner(scn: MobileScenario, robot: RobotSpec, barrier: Barrier) -> SteeringCBFRRT:
    """CBF-RRT for ``robot`` against ``barrier``, with its model, input bounds and options."""
    lo, hi = input_bounds(robot)
    qp = SafetyFilter(lo, hi, backend=scn.planner.qp_backend, closed_form=scn.planner.closed_form)
    return SteeringCBFRRT(model_for(scn, robot), barrier, qp, planner_options(scn, robot))


def robot_gap(scn: MobileScenario) -> float:
    """What two robots' planned paths keep between them beyond their radii [m]
    (``planner.robot_separation``)."""
    if scn.planner.robot_separation == "tracker":
        return scn.sim.robot_separation()
    return scn.planner.margin


def priority_order(scn: MobileScenario, seed: int) -> list[int]:
    """Planning order of the robots (indices into ``scn.robots``).

    ``"random"`` draws a permutation from a generator of its own, seeded by ``seed``
    (independent of the robots' sampling generators), so a seed fixes the order.
    """
    spec = scn.planner.priority_order
    n = len(scn.robots)
    if spec in ("file", "adaptive"):
        return list(range(n))
    if spec == "random":
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0x5052,)))
        return [int(i) for i in rng.permutation(n)]
    return [int(i) for i in spec]


def plan_all(scn: MobileScenario, seed: int, order: list[int] | None = None,
             on_edge=None, iteration_caps: dict[int, int] | None = None,
             abort_if: set[int] | None = None) -> list[RobotPlan]:
    """Plan every robot in priority ``order`` (default: file order); returns plans in file order.

    Each robot draws from its own generator, spawned from ``seed``, so a robot's tree
    does not depend on how many numbers another robot consumed.  ``iteration_caps``:
    robot index -> an iteration budget below its own (:func:`plan_prioritised`).
    ``abort_if``: planning stops at the first of these robots that finds no plan; the
    robots after it have ``None`` (the plans before it are those of the whole round: a
    robot sees only the robots before it).
    """
    order = list(range(len(scn.robots))) if order is None else list(order)
    if sorted(order) != list(range(len(scn.robots))):
        raise InputError(f"priority order {order} is not a permutation of the robot indices")
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(scn.robots))]
    plans: dict[int, RobotPlan] = {}
    planned: list[tuple[int, PlanResult]] = []
    buckets = []  # each planned path's time buckets (PathDiscs), computed once
    for rank, i in enumerate(order):
        robot = scn.robots[i]
        circles = circle_discs(scn, robot)
        others = PathDiscs(
            [(res.path_t, res.path_x) for _, res in planned],
            [robot.radius + scn.robots[j].radius + robot_gap(scn) for j, _ in planned],
            buckets, checked=max(len(planned) - 1, 0),  # the earlier ones: checked before
        )
        discs = DiscUnion([circles, others]) if len(others) else circles
        barrier = barrier_for(scn, robot, discs)
        circle_barrier = barrier_for(scn, robot, circles)
        x0 = initial_state(robot)
        h0 = barrier.values(x0, 0.0)
        start_safe = bool(np.all(h0 >= 0))
        if not start_safe and robot.unsafe_start == "reject":
            j = int(np.argmin(h0))
            raise InputError(
                f"{robot.name}: start {robot.start} violates barrier {barrier.labels[j]} "
                f"(h = {h0[j]:.3g} < 0)"
            )
        planner = make_planner(scn, robot, barrier)
        cap = (iteration_caps or {}).get(i)
        if cap is not None and cap < planner.opt.max_iterations:
            planner.opt = replace(planner.opt, max_iterations=cap)  # read by plan() only
        cb = (lambda it, tree, _i=i: on_edge(_i, it, tree)) if on_edge else None
        res = planner.plan(x0, np.array(robot.goal), rngs[i], on_edge=cb)
        plans[i] = RobotPlan(robot, res, barrier, circle_barrier, start_safe, x0, rank)
        if res.success:
            planned.append((i, res))
            buckets.append(path_buckets(res.path_t, res.path_x))
        elif abort_if and i in abort_if:
            break
    return [plans.get(i) for i in range(len(scn.robots))]


def plan_prioritised(scn: MobileScenario, seed: int, on_order=None):
    """Every robot planned in the scenario's priority order: ``(plans in file order, the
    order, attempts)``.  With ``"adaptive"``, while some robot finds no plan, the first
    such robot (in priority order) that has not moved yet moves to the front and every
    robot is planned again (at most once per robot: ``attempts <= N``).  With
    ``planner.adaptive_iterations``, a robot that has not moved yet plans with at most that
    many iterations (failing within it moves it).  ``on_order(order)`` is called before
    each attempt (a log line)."""
    order = priority_order(scn, seed)
    moved: set[int] = set()
    attempts = 0
    adaptive = scn.planner.priority_order == "adaptive"
    trial = scn.planner.adaptive_iterations if adaptive else None
    while True:
        if on_order is not None:
            on_order(order)
        caps = None if trial is None else {i: trial for i in order if i not in moved}
        # The first robot that has not moved and finds no plan decides the next order, so
        # an adaptive round stops there (the robots after it cannot change that choice).
        abort = {i for i in order if i not in moved} if adaptive else None
        plans = plan_all(scn, seed, order, iteration_caps=caps, abort_if=abort)
        attempts += 1
        failed = [i for i in order
                  if plans[i] is not None and not plans[i].result.success and i not in moved]
        if not adaptive or not failed:
            return plans, order, attempts
        moved.add(failed[0])
        order = [failed[0]] + [i for i in order if i != failed[0]]


def replan(scn: MobileScenario, plan: RobotPlan, x0, t0: float, others_xy, others_r,
           seed: int, attempt: int) -> PlanResult:
    """Plan robot ``plan.spec`` again from state ``x0`` at time ``t0`` (bounded waiting).

    The circles keep moving on absolute time; the other robots are discs where they stand
    now (``others_xy (K, 2)``, radii ``others_r (K,)``: their radii and the separation the
    tracker keeps), grown by this robot's radius and, with ``planner.robot_separation =
    "margin"``, the planner margin too.  A start inside the planner's margin is allowed: the barrier's
    condition drives the tree out of it (``unsafe_start = "recover"``).  The generator is
    drawn from ``seed``, the robot and ``attempt``, so a replan is reproducible.
    """
    robot = plan.spec
    i = scn.robots.index(robot)
    circles = circle_discs(scn, robot)
    xy = np.asarray(others_xy, float).reshape(-1, 2)
    if len(xy):
        extra = scn.planner.margin if scn.planner.robot_separation == "margin" else 0.0
        r = np.asarray(others_r, float) + robot.radius + extra
        discs = ConstantVelocityDiscs(np.vstack([circles.centers, xy]),
                                      np.vstack([circles.velocities, np.zeros_like(xy)]),
                                      np.concatenate([circles.radii, r]))
    else:
        discs = circles
    planner = make_planner(scn, robot, barrier_for(scn, robot, discs))
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0x5250, i, attempt)))
    return planner.plan(np.asarray(x0, float), np.array(robot.goal), rng, t_init=float(t0))


def with_result(plan: RobotPlan, result: PlanResult) -> RobotPlan:
    """``plan`` following ``result`` instead (a replan); barriers and rank unchanged."""
    return replace(plan, result=result)
