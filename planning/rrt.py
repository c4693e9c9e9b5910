r"""Steering CBF-RRT (paper Alg. 3 / Fig. 2, after Yang et al. 2019).

No nearest-neighbour search and no collision checker: pick a vertex, draw a
steering parameter, and integrate ``n_sub`` sub-steps of the dynamics under the
CBF-QP safety filter (SafeSteer).  Vertices are time-stamped ``(x, t)`` so that an
edge grown from a vertex at time ``t`` sees moving obstacles where they are then.

Sampling, with ``eta`` read as the paper's "ratio of random to biased selection":
a pick is *random* with probability ``eta / (1 + eta)`` and *biased* otherwise
(``eta = 0``: always biased; ``eta = 1``: half and half).

* vertex sampling ``"uniform"`` (paper §6), or ``"mixed"`` (§7.5.1): random =
  uniform over vertices, biased = uniform among the vertices with the fewest
  children;
* state sampling ``"goal-biased"`` (§4.3), or ``"mixed"`` (§7.5.2): random = a
  uniform direction, biased = the Gaussian goal-biased direction (``sigma^2``).

An edge that turns infeasible part-way is kept up to that sub-step (§7.4).  The
goal is reached when a sub-node enters the goal ball; the edge ends there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields

import numpy as np

from cbfrrt.planning.cbf.barriers import Barrier
from cbfrrt.planning.cbf.safety_filter import QPStatus, SafetyFilter
from cbfrrt.planning.compiled_steer import compile_steer


@dataclass(frozen=True)
class PlannerOptions:
    """Parameters of steering CBF-RRT. Times in seconds."""

    n_sub: int = 100  # sub-steps per edge (paper eq. 5)
    edge_duration: float = 1.0  # duration of one full edge [s]
    sigma2: float = 0.2  # variance of the goal-biased heading [rad^2]
    vertex_sampling: str = "mixed"  # "uniform" | "mixed"
    eta_vs: float = 1.0
    fewest_children_tie: str = "newest"  # "newest" | "oldest" | "random"
    state_sampling: str = "goal-biased"  # "goal-biased" | "mixed"
    eta_ss: float = 1.0
    goal_radius: float = 0.25
    max_iterations: int = 5000
    max_time_s: float = 10.0
    compiled: bool = True  # one compiled call per edge where the kernels cover it (False: numpy)
    cull: bool = True  # compiled planar edges see only the discs that can matter (same tree)
    # Stop when the QP at the only live vertex is infeasible: its rows and bounds do not
    # depend on the steering parameter, so every later edge would be empty too (the same
    # tree and outcome, without the rest of the budget).  False: spend the budget.
    stop_dead_end: bool = False

    def __post_init__(self):
        if self.vertex_sampling not in ("uniform", "mixed"):
            raise ValueError(
                f"vertex_sampling must be 'uniform' or 'mixed', not {self.vertex_sampling!r}"
            )
        if self.state_sampling not in ("goal-biased", "mixed"):
            raise ValueError(
                f"state_sampling must be 'goal-biased' or 'mixed', not {self.state_sampling!r}"
            )

    @property
    def dt(self) -> float:
        return self.edge_duration / self.n_sub

    @classmethod
    def from_spec(cls, spec, **overrides) -> PlannerOptions:
        """Options read from any object with attributes of the same names (a scenario's
        planner table); ``overrides`` (e.g. the robot's goal radius) take precedence."""
        values = {f.name: getattr(spec, f.name) for f in fields(cls) if hasattr(spec, f.name)}
        values.update(overrides)
        return cls(**values)


@dataclass
class Tree:
    """Vertices with times, parents, child counts, and each edge's sub-node polyline.

    ``edge_states[i]`` / ``edge_times[i]`` is the polyline of the edge that ends at
    vertex ``i + 1`` (vertex 0 is the root), first point = its parent vertex.
    """

    states: list[np.ndarray] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)
    children: list[int] = field(default_factory=list)
    edge_states: list[np.ndarray] = field(default_factory=list)
    edge_times: list[np.ndarray] = field(default_factory=list)
    leaves: list[int] = field(default_factory=list)  # live vertices without children, ascending
    live: list[int] = field(default_factory=list)  # vertices an edge can grow from, ascending

    def add(self, x, t, parent: int, poly_x=None, poly_t=None, dead: bool = False) -> int:
        """Add a vertex (and the edge from ``parent``).  ``dead``: the QP at ``(x, t)`` is
        infeasible (the end of an edge cut by §7.4), so every edge from it would be empty:
        it is kept in the tree but never sampled (not in ``live`` nor ``leaves``)."""
        self.states.append(np.asarray(x, float))
        self.times.append(float(t))
        self.parents.append(parent)
        self.children.append(0)
        if parent >= 0:
            self.children[parent] += 1
            if self.children[parent] == 1 and self.leaves and self.leaves[-1] == parent:
                self.leaves.pop()
            elif self.children[parent] == 1:
                self.leaves.remove(parent)
            self.edge_states.append(poly_x)
            self.edge_times.append(poly_t)
        v = len(self.states) - 1
        if not dead:
            self.live.append(v)
            self.leaves.append(v)
        return v

    def kill(self, v: int) -> None:
        """Stop sampling vertex ``v``: a dead end (an edge from it was infeasible at its
        first sub-step)."""
        self.live.remove(v)
        if v in self.leaves:
            self.leaves.remove(v)

    def fewest_children_live(self) -> list[int]:
        """The live vertices with the fewest children, ascending."""
        least = min(self.children[v] for v in self.live)
        return [v for v in self.live if self.children[v] == least]

    def __len__(self) -> int:
        return len(self.states)

    @property
    def n_subnodes(self) -> int:
        return 1 + sum(len(e) - 1 for e in self.edge_states)

    def path_to(self, v: int) -> tuple[np.ndarray, np.ndarray]:
        """Times ``(K,)`` and states ``(K, n)`` of every sub-node from the root to ``v``."""
        chain = []
        while v > 0:
            chain.append(v - 1)
            v = self.parents[v]
        if not chain:
            return np.array([self.times[0]]), self.states[0][None].copy()
        chain.reverse()
        xs = [self.edge_states[chain[0]][:1]] + [self.edge_states[e][1:] for e in chain]
        ts = [self.edge_times[chain[0]][:1]] + [self.edge_times[e][1:] for e in chain]
        return np.concatenate(ts), np.concatenate(xs)

    def as_arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays for saving: vertices, parents, and concatenated edge polylines."""
        lengths = np.array([len(e) for e in self.edge_states], dtype=np.int64)
        n = len(self.states[0]) if self.states else 0
        return {
            "vertex_states": np.array(self.states).reshape(-1, n),
            "vertex_times": np.array(self.times),
            "vertex_parents": np.array(self.parents, dtype=np.int64),
            "edge_offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            "edge_states": (
                np.concatenate(self.edge_states) if self.edge_states else np.zeros((0, n))
            ),
            "edge_times": np.concatenate(self.edge_times) if self.edge_times else np.zeros(0),
        }


@dataclass
class PlanStats:
    iterations: int = 0
    edges: int = 0
    edges_truncated: int = 0  # edges cut short by an infeasible QP (kept, §7.4)
    empty_edges: int = 0  # nothing added: infeasible at the first sub-step, or cut there
    edges_cut_unsafe: int = 0  # ended before a sub-node where some h turned negative
    substeps: int = 0
    plan_time_s: float = 0.0
    qp_time_s: float = 0.0
    qp_solves: int = 0
    qp_infeasible: int = 0
    qp_not_converged: int = 0
    qp_skipped: int = 0
    kernel_time_s: float = 0.0  # inside the compiled edge calls (sub-steps they integrate)
    stop_reason: str = ""


@dataclass
class PlanResult:
    success: bool
    path_t: np.ndarray  # (K,)
    path_x: np.ndarray  # (K, n)
    tree: Tree
    stats: PlanStats
    goal_vertex: int = -1


class SteeringCBFRRT:
    """Steering CBF-RRT over a planning model, a barrier stack and input bounds.

    ``model`` is one of :mod:`cbfrrt.planning.dynamics`; ``barrier`` gives the CBF rows over
    ``model``'s input; ``qp`` is the safety filter (its bounds are the input bounds).
    ``goal_distance(X) -> (K,)`` measures the distance of states to the goal
    (default: Euclidean on the first ``len(goal)`` components).
    """

    def __init__(self, model, barrier: Barrier, qp: SafetyFilter, options: PlannerOptions,
                 goal_dims: int = 2):
        self.model = model
        self.barrier = barrier
        self.qp = qp
        self.opt = options
        self.goal_dims = goal_dims
        self.kernel = (compile_steer(model, barrier, qp, options.n_sub, options.cull)
                       if options.compiled else None)

    # ------------------------------------------------------------------ SafeSteer
    def safe_steer(self, x0, t0, steer, goal, stats: PlanStats):
        """Integrate one edge; returns (states (K,n), times (K,), reached_goal, status).

        Every sub-step ``k`` at state ``x_k``, time ``t_k = t0 + k dt``: the CBF rows at
        ``(x_k, t_k)``, ``u_k`` the safety filter's answer for ``u_ref(x_k)`` (``u_ref``
        itself when it satisfies every row within ``1e-10`` and the bounds),
        ``x_{k+1} = step(x_k, u_k)``; the edge ends when a sub-node enters the goal ball,
        and is cut before the first sub-step whose QP is infeasible (§7.4).  A sub-node
        where some barrier ``h`` turns negative (it was ``>= 0`` at the sub-node before) is
        not accepted: the discrete step can overshoot where ``h`` is not convex (arms) or
        the CBF holds in continuous time only (unicycle); the edge ends before it.

        With ``compiled`` (and a robot the kernels cover, :mod:`cbfrrt.planning.compiled_steer`)
        one compiled call integrates the edge and hands back only the QPs its exact forms
        cannot decide; otherwise :meth:`reference_steer` does it in numpy.
        """
        if self.kernel is None:
            return self.reference_steer(x0, t0, steer, goal, stats)
        out = self._compiled_steer(x0, t0, steer, self._goal_array(goal), stats)
        self.kernel.flush()
        return out

    def _goal_array(self, goal):
        return np.ascontiguousarray(np.asarray(goal, float)[: self.goal_dims])

    def _compiled_steer(self, x0, t0, steer, goal_g, stats: PlanStats):
        opt = self.opt
        X, reached, status = self.kernel.steer(x0, t0, steer, goal_g, opt.goal_radius ** 2,
                                               opt.n_sub, opt.dt)
        stats.substeps += len(X) - 1
        stats.edges_cut_unsafe += self.kernel.last_cut
        return X, t0 + opt.dt * np.arange(len(X)), reached, status

    def reference_steer(self, x0, t0, steer, goal, stats: PlanStats):
        """:meth:`safe_steer` one sub-step at a time with ``Barrier.rows_batch``,
        ``SafetyFilter.solve`` and ``model.step``: the reference of the kernels."""
        opt, dt = self.opt, self.opt.dt
        model, barrier, qp = self.model, self.barrier, self.qp
        r_goal2 = opt.goal_radius ** 2
        goal_g = goal[: self.goal_dims]
        x = np.asarray(x0, float)
        xs = [x]
        status, reached = QPStatus.SKIPPED, False
        neg = barrier.values(x, t0) < 0.0
        for k in range(opt.n_sub):
            A, b = barrier.rows_batch(x[None], np.array([t0 + dt * k]))
            res = qp.solve(model.reference(x, steer), A[0], b[0])
            if not res.status.ok:
                status = res.status
                break
            x = model.step(x, res.u, dt)
            neg_next = barrier.values(x, t0 + dt * (k + 1)) < 0.0
            if np.any(neg_next & ~neg):
                stats.edges_cut_unsafe += 1
                break
            neg = neg_next
            xs.append(x)
            if np.sum((x[: self.goal_dims] - goal_g) ** 2) <= r_goal2:
                reached = True
                break
        X = np.array(xs)
        stats.substeps += len(X) - 1
        return X, t0 + dt * np.arange(len(X)), reached, status

    # ------------------------------------------------------------------ sampling
    def _pick_vertex(self, rng, tree: Tree) -> int:
        opt = self.opt
        live = tree.live
        if opt.vertex_sampling == "uniform" or rng.random() < opt.eta_vs / (1.0 + opt.eta_vs):
            return int(live[rng.integers(len(live))])
        # Every live vertex enters as a leaf, so the fewest children are 0: the leaves
        # (unless every live vertex has children, all of them dead ends).
        fewest = tree.leaves or tree.fewest_children_live()
        if opt.fewest_children_tie == "newest":
            return int(fewest[-1])
        if opt.fewest_children_tie == "oldest":
            return int(fewest[0])
        return int(fewest[rng.integers(len(fewest))])

    def _biased_state(self, rng) -> bool:
        opt = self.opt
        if opt.state_sampling == "goal-biased":
            return True
        return not rng.random() < opt.eta_ss / (1.0 + opt.eta_ss)

    # ------------------------------------------------------------------ main loop
    def plan(self, x_init, goal, rng: np.random.Generator, t_init: float = 0.0,
             on_edge=None) -> PlanResult:
        """Grow the tree from ``x_init`` until a sub-node enters the goal ball.

        ``on_edge(iteration, tree)`` is called after each added edge (progress,
        recording); it must not change the tree.
        """
        opt = self.opt
        goal = np.asarray(goal, float)
        stats = PlanStats()
        tree = Tree()
        tree.add(np.asarray(x_init, float), t_init, -1)
        q0 = self.qp.stats.as_dict()
        k0 = self.kernel.kernel_time_s if self.kernel is not None else 0.0
        start = time.perf_counter()
        deadline = start + opt.max_time_s
        goal_vertex = -1
        x0 = np.asarray(x_init, float)
        if np.sum((x0[: self.goal_dims] - goal[: self.goal_dims]) ** 2) <= opt.goal_radius ** 2:
            goal_vertex = 0
            stats.stop_reason = "start in goal region"
        goal_g = self._goal_array(goal)
        while goal_vertex < 0:
            if stats.iterations >= opt.max_iterations:
                stats.stop_reason = f"iteration budget ({opt.max_iterations}) exhausted"
                break
            if time.perf_counter() > deadline:
                stats.stop_reason = f"time budget ({opt.max_time_s} s) exhausted"
                break
            stats.iterations += 1
            v = self._pick_vertex(rng, tree)
            xv, tv = tree.states[v], tree.times[v]
            steer = self.model.sample_steer(rng, xv, goal, opt.sigma2, self._biased_state(rng))
            if self.kernel is not None:
                X, T, reached, status = self._compiled_steer(xv, tv, steer, goal_g, stats)
            else:
                X, T, reached, status = self.reference_steer(xv, tv, steer, goal, stats)
            if len(X) < 2:
                stats.empty_edges += 1
                if status is QPStatus.INFEASIBLE and len(tree.live) > 1:
                    tree.kill(v)  # as a cut edge's end: no steering parameter helps
                elif status is QPStatus.INFEASIBLE and opt.stop_dead_end:
                    stats.stop_reason = "the only live vertex is infeasible: no edge can grow"
                    break
                continue
            if not status.ok:
                stats.edges_truncated += 1
            # The end of an edge cut by an infeasible QP is a dead end: that QP (rows and
            # bounds at (x, t)) does not depend on the steering parameter.
            new = tree.add(X[-1], T[-1], v, X, T, dead=status is QPStatus.INFEASIBLE)
            stats.edges += 1
            if on_edge is not None:
                on_edge(stats.iterations, tree)
            if reached:
                goal_vertex = new
                stats.stop_reason = "goal reached"
        if goal_vertex < 0 and len(tree) == 1 and stats.empty_edges:
            stats.stop_reason += "; every edge was infeasible at its first sub-step"
        if self.kernel is not None:
            self.kernel.flush()
            stats.kernel_time_s = self.kernel.kernel_time_s - k0
        stats.plan_time_s = time.perf_counter() - start
        q1 = self.qp.stats.as_dict()
        stats.qp_solves = q1["solves"] - q0["solves"]
        stats.qp_infeasible = q1["infeasible"] - q0["infeasible"]
        stats.qp_not_converged = q1["not_converged"] - q0["not_converged"]
        stats.qp_skipped = q1["skipped"] - q0["skipped"]
        stats.qp_time_s = q1["solve_time_s"] - q0["solve_time_s"]
        if goal_vertex >= 0:
            pt, px = tree.path_to(goal_vertex)
            return PlanResult(True, pt, px, tree, stats, goal_vertex)
        return PlanResult(False, np.zeros(0), np.zeros((0, len(x0))), tree, stats)
