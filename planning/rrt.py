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

from planning.barriers import Barrier
from planning.safety_filter import QPStatus, SafetyFilter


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
    batch: bool = True  # skip QPs exactly by rolling out u_ref ahead (False: one check per step)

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

    def add(self, x, t, parent: int, poly_x=None, poly_t=None) -> int:
        self.states.append(np.asarray(x, float))
        self.times.append(float(t))
        self.parents.append(parent)
        self.children.append(0)
        if parent >= 0:
            self.children[parent] += 1
            self.edge_states.append(poly_x)
            self.edge_times.append(poly_t)
        return len(self.states) - 1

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
    empty_edges: int = 0  # infeasible at the first sub-step: nothing added
    substeps: int = 0
    plan_time_s: float = 0.0
    qp_time_s: float = 0.0
    qp_solves: int = 0
    qp_infeasible: int = 0
    qp_not_converged: int = 0
    qp_skipped: int = 0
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

    ``model`` is one of :mod:`planning.dynamics`; ``barrier`` gives the CBF rows over
    ``model``'s input; ``qp`` is the safety filter (its bounds are the input bounds).
    ``goal_distance(X) -> (K,)`` measures the distance of states to the goal
    (default: Euclidean on the first ``len(goal)`` components).
    """

    RESUME = 8  # batch mode: QP-free sub-steps in a row before windows resume

    def __init__(self, model, barrier: Barrier, qp: SafetyFilter, options: PlannerOptions,
                 goal_dims: int = 2):
        self.model = model
        self.barrier = barrier
        self.qp = qp
        self.opt = options
        self.goal_dims = goal_dims

    # ------------------------------------------------------------------ SafeSteer
    def safe_steer(self, x0, t0, steer, goal, stats: PlanStats):
        """Integrate one edge; returns (states (K,n), times (K,), reached_goal, status).

        Every sub-step ``k`` at state ``x_k``, time ``t_k = t0 + k dt`` does the same
        thing: if ``u_ref(x_k)`` satisfies every CBF row (slack ``1e-10``) and the
        input bounds it is applied as is (the QP's minimiser, no solve), otherwise
        the QP gives ``u_k``; ``x_{k+1} = step(x_k, u_k)``.  How that is evaluated
        does not change the result (``tests/test_speed_exactness.py``):

        * ``batch=False``: the reference, one sub-step at a time through
          ``rollout``/``rows_batch``;
        * ``batch=True``: windows of ``u_ref`` rollouts are checked at once
          (``rollout`` has the arithmetic of repeated ``step`` calls), doubling while
          they are accepted; after a QP step the edge goes on one sub-step at a
          time with the single-state fast paths (``rows_at``, ``step``), where
          the QP is typically active again at once (exponential CBFs), and returns
          to windows after ``RESUME`` consecutive QP-free sub-steps.
        """
        opt, dt = self.opt, self.opt.dt
        model, barrier, qp = self.model, self.barrier, self.qp
        r_goal2 = opt.goal_radius ** 2
        gd = self.goal_dims
        goal_g = goal[:gd]
        xs = [np.asarray(x0, float)[None]]
        x, k = xs[0][0], 0
        window = opt.n_sub if opt.batch else 1
        status = QPStatus.SKIPPED
        n_rows = barrier.n_rows
        u_min, u_max = qp.u_min, qp.u_max
        lo_l, hi_l, goal_l = u_min.tolist(), u_max.tolist(), goal_g.tolist()
        py_sums = model.n_u <= 2
        py_goal = gd < 8  # np.sum adds fewer than 8 terms in index order
        stepwise, free = False, 0
        while k < opt.n_sub:
            if stepwise:
                # One sub-step with the single-state fast paths, in Python floats: the
                # rows as lists (Barrier.rows_py), the goal test summed in index order as
                # np.sum does, and for one or two inputs the row check too (einsum sums
                # three or more terms in another order; bit for bit either way,
                # tests/test_speed_exactness.py).
                u = model.reference(x, steer)
                ul = u.tolist()
                ok = all(lo <= v <= hi for lo, v, hi in zip(lo_l, ul, hi_l, strict=True))
                if n_rows:
                    A_l, b_l = barrier.rows_py(x, t0 + dt * k)
                    if ok and not py_sums:
                        A = np.array(A_l, float).reshape(len(b_l), model.n_u)
                        ok = bool(np.all(np.einsum("mi,i->m", A, u) >= np.array(b_l) - 1e-10))
                    elif ok and len(ul) == 2:
                        u0, u1 = ul
                        ok = all(a[0] * u0 + a[1] * u1 >= bj - 1e-10
                                 for a, bj in zip(A_l, b_l, strict=True))
                    elif ok:  # one input
                        u0 = ul[0]
                        ok = all(a[0] * u0 >= bj - 1e-10 for a, bj in zip(A_l, b_l, strict=True))
                else:
                    A_l, b_l = [], []
                if ok:
                    qp.stats.calls += 1
                    qp.stats.skipped += 1
                    free += 1
                else:
                    res = qp.solve_lists(ul, A_l, b_l)
                    if not res.status.ok:
                        status = res.status
                        break
                    u, free = res.u, 0
                x = model.step(x, u, dt)
                xs.append(x[None])
                k += 1
                if py_goal:
                    dg = 0.0
                    for xi, gi in zip(x[:gd].tolist(), goal_l, strict=True):
                        dg += (xi - gi) * (xi - gi)
                else:  # np.sum adds 8 or more terms pairwise: use it, as the batch path
                    dg = np.sum((x[:gd] - goal_g) ** 2)
                if dg <= r_goal2:
                    return self._finish(xs, t0, dt, k, stats, True, status)
                if free >= self.RESUME:
                    stepwise, window = False, self.RESUME
                continue
            n = min(window, opt.n_sub - k)
            X, U = model.rollout(x, steer, n, dt)
            T = t0 + dt * (k + np.arange(n))
            if n_rows:
                A, b = barrier.rows_batch(X[:-1], T)
                lhs = np.einsum("kmi,ki->km", A, U)
                ok = np.all(lhs >= b - 1e-10, axis=1)
            else:
                A, b = np.zeros((n, 0, model.n_u)), np.zeros((n, 0))
                ok = np.ones(n, bool)
            ok &= np.all((U >= u_min) & (U <= u_max), axis=1)
            j = n if ok.all() else int(np.argmin(ok))
            # Accepted: the steps from states 0..j-1 (u_ref feasible there).
            if j:
                acc = X[1 : j + 1]
                dg = np.sum((acc[:, :gd] - goal_g) ** 2, axis=1)
                hit = np.flatnonzero(dg <= r_goal2)
                qp.stats.calls += j
                qp.stats.skipped += j
                if hit.size:
                    xs.append(acc[: hit[0] + 1])
                    k += hit[0] + 1
                    return self._finish(xs, t0, dt, k, stats, True, status)
                xs.append(acc)
                k += j
                x = acc[-1]
            if j == n:
                window = min(2 * window, opt.n_sub) if opt.batch else 1
                continue
            # QP step at state X[j].
            res = qp.solve(U[j], A[j], b[j])
            if not res.status.ok:
                status = res.status
                break
            x = model.step(x, res.u, dt)
            xs.append(x[None])
            k += 1
            if np.sum((x[:gd] - goal_g) ** 2) <= r_goal2:
                return self._finish(xs, t0, dt, k, stats, True, status)
            stepwise, free = opt.batch, 0
        return self._finish(xs, t0, dt, k, stats, False, status)

    @staticmethod
    def _finish(xs, t0, dt, k, stats, reached, status):
        X = np.concatenate(xs)
        stats.substeps += k
        return X, t0 + dt * np.arange(len(X)), reached, status

    # ------------------------------------------------------------------ sampling
    def _pick_vertex(self, rng, tree: Tree) -> int:
        opt = self.opt
        if opt.vertex_sampling == "uniform" or rng.random() < opt.eta_vs / (1.0 + opt.eta_vs):
            return int(rng.integers(len(tree)))
        counts = np.asarray(tree.children)
        fewest = np.flatnonzero(counts == counts.min())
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
        start = time.perf_counter()
        deadline = start + opt.max_time_s
        goal_vertex = -1
        x0 = np.asarray(x_init, float)
        if np.sum((x0[: self.goal_dims] - goal[: self.goal_dims]) ** 2) <= opt.goal_radius ** 2:
            goal_vertex = 0
            stats.stop_reason = "start in goal region"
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
            X, T, reached, status = self.safe_steer(xv, tv, steer, goal, stats)
            if len(X) < 2:
                stats.empty_edges += 1
                continue
            if not status.ok:
                stats.edges_truncated += 1
            new = tree.add(X[-1], T[-1], v, X, T)
            stats.edges += 1
            if on_edge is not None:
                on_edge(stats.iterations, tree)
            if reached:
                goal_vertex = new
                stats.stop_reason = "goal reached"
        if goal_vertex < 0 and len(tree) == 1 and stats.empty_edges:
            stats.stop_reason += "; every edge was infeasible at its first sub-step"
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
