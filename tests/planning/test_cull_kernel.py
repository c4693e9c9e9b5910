"""Culling of the planar edge kernel (planning.mobile.cull_kernel): the culled and the
unculled planners grow the same trees bit for bit; the compiled scan is its numpy
reference; the time buckets hold the path; and a left-out row does hold with slack at
every input within the certified norm."""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib

import numpy as np
import pytest

from cbfrrt.experiments import scenario
from cbfrrt.experiments.mobile import plan as mobile_plan
from cbfrrt.planning.compiled_steer import cull_params
from cbfrrt.planning.dynamics import ConstantSpeedUnicycle, SingleIntegrator
from cbfrrt.planning.mobile.barriers import DiscBarrier, UnicycleDiscECBF
from cbfrrt.planning.mobile.cull_kernel import cull_scan, cull_scan_reference
from cbfrrt.planning.mobile.obstacles import (
    BUCKET_S,
    ConstantVelocityDiscs,
    DiscUnion,
    PathDiscs,
    path_buckets,
)


def swarm(count: int, kind: str = "single-integrator"):
    data = tomllib.loads((scenario.SCENARIO_DIR / "swarm-16.toml").read_text(encoding="utf-8"))
    data = copy.deepcopy(data)
    data["robot_groups"][0]["count"] = count
    data["robot_groups"][0]["kind"] = kind
    data["planner"]["max_iterations"] = 300
    if kind == "unicycle":
        data["sim"]["tracker"] = "plain"
    return scenario.parse(data, f"swarm-{count}")


def plan(scn, seed, cull, monkeypatch):
    orig = mobile_plan.planner_options
    monkeypatch.setattr(mobile_plan, "planner_options",
                        lambda s, r: dataclasses.replace(orig(s, r), cull=cull))
    made = []
    make = mobile_plan.make_planner

    def keep(s, r, b):
        made.append(make(s, r, b))
        return made[-1]

    monkeypatch.setattr(mobile_plan, "make_planner", keep)
    return mobile_plan.plan_all(scn, seed), made


@pytest.mark.parametrize("count, kind", [(4, "single-integrator"), (8, "single-integrator"),
                                         (6, "unicycle")])
def test_culled_and_unculled_planners_grow_the_same_tree(count, kind, monkeypatch):
    scn = swarm(count, kind)
    kept = discs = 0
    for seed in (0, 1, 2):
        full, _ = plan(scn, seed, False, monkeypatch)
        culled, planners = plan(scn, seed, True, monkeypatch)
        for a, b in zip(full, culled, strict=True):
            ta, tb = a.result.tree, b.result.tree
            assert a.result.success == b.result.success
            assert np.array_equal(a.result.path_x, b.result.path_x)
            assert np.array_equal(a.result.path_t, b.result.path_t)
            assert len(ta.edge_states) == len(tb.edge_states)
            for ea, eb in zip(ta.edge_states, tb.edge_states, strict=True):
                assert np.array_equal(ea, eb)
            assert a.result.stats.qp_solves == b.result.stats.qp_solves
        for p in planners:
            d = p.kernel.tables[1]
            assert d.cull.on
            kept += d.cull.state[4]
            discs += d.cull.state[2] * (len(d.cv_r2) + len(d.p_r2))
    if kind == "single-integrator":  # (the unicycle's rows hold for every turn rate only
        assert kept < discs  # far away: this arena is too small for it to leave any out)


def _tables(rng, kind):
    """Random circles and paths as the kernel tables of a disc barrier, culling on."""
    M, P = rng.integers(0, 5), rng.integers(0, 6)
    circles = ConstantVelocityDiscs(rng.uniform(-5, 5, (M, 2)), rng.uniform(-0.3, 0.3, (M, 2)),
                                    rng.uniform(0.2, 0.8, M))
    paths = []
    for _ in range(P):
        n = int(rng.integers(1, 40))
        t = np.cumsum(rng.uniform(0.01, 0.3, n)) - rng.uniform(0, 0.5)
        paths.append((t, np.cumsum(rng.normal(0, 0.1, (n, 2)), axis=0) + rng.uniform(-5, 5, 2)))
    discs = DiscUnion([circles, PathDiscs(paths, rng.uniform(0.2, 0.4, P),
                                          [path_buckets(t, x) for t, x in paths])])
    if kind == 1:
        model = ConstantSpeedUnicycle(1.0, 2.0, 3.0)
        bar = UnicycleDiscECBF(discs, 1.0, 2.0, 4.0)
    else:
        model = SingleIntegrator(2, 0.5)
        bar = DiscBarrier(discs, 1.0)
    tab = bar.kernel_data()
    return bar, tab._replace(cull=tab.cull._replace(on=True, par=cull_params(model)))


@pytest.mark.parametrize("kind", [0, 1])
def test_cull_scan_is_its_reference(kind):
    rng = np.random.default_rng(kind)
    for _ in range(200):
        _, tab = _tables(rng, kind)
        ax, ay = rng.uniform(-6, 6, 2)
        ta = float(rng.uniform(-1, 8))
        n, cap = cull_scan(kind, 1.0, tab, ax, ay, ta, ta + 0.5)
        kept, cap_ref = cull_scan_reference(kind, 1.0, tab, ax, ay, ta, ta + 0.5)
        assert np.array_equal(tab.cull.cand[:n], kept)
        assert cap == cap_ref or math.isclose(cap, cap_ref, rel_tol=1e-12)


def test_cull_scan_without_discs():
    rng = np.random.default_rng(0)
    bar = DiscBarrier(ConstantVelocityDiscs(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)), 1.0)
    tab = bar.kernel_data()
    tab = tab._replace(cull=tab.cull._replace(on=True, par=cull_params(SingleIntegrator(2, 0.5))))
    assert cull_scan(0, 0.0, tab, *rng.uniform(-1, 1, 2), 0.0, 0.5) == (0, math.inf)
    kept, cap = cull_scan_reference(0, 0.0, tab, 0.0, 0.0, 0.0, 0.5)
    assert len(kept) == 0 and cap == math.inf


def test_path_buckets_hold_the_path():
    rng = np.random.default_rng(3)
    for n in (1, 2, 50):
        t = np.cumsum(rng.uniform(0.01, 0.7, n))
        x = np.cumsum(rng.normal(0, 0.3, (n, 2)), axis=0)
        boxes, vmax = path_buckets(t, x)
        discs = PathDiscs([(t, x)], [0.1], [(boxes, vmax)])
        ts = np.concatenate([rng.uniform(-1, t[-1] + 1, 500), t])
        pos, vel = discs.state_batch(ts)
        b = np.clip(np.floor(ts / BUCKET_S), 0, len(boxes) - 1).astype(int)
        box = boxes[b]
        assert np.all((pos[:, 0, 0] >= box[:, 0]) & (pos[:, 0, 0] <= box[:, 1]))
        assert np.all((pos[:, 0, 1] >= box[:, 2]) & (pos[:, 0, 1] <= box[:, 3]))
        assert np.all(np.hypot(*vel[:, 0].T) <= vmax[b] * (1 + 1e-12))


@pytest.mark.parametrize("kind", [0, 1])
def test_left_out_rows_hold_within_the_certified_norm(kind):
    """At any point within delta of the anchor and time in the chunk, and any input of
    norm up to the certified one, every left-out row keeps a slack of eps |a|."""
    rng = np.random.default_rng(10 + kind)
    checked = 0
    for _ in range(100):
        bar, tab = _tables(rng, kind)
        delta, t_chunk, eps = tab.cull.par[0], tab.cull.par[1], tab.cull.par[4]
        ax, ay = rng.uniform(-6, 6, 2)
        ta = float(rng.uniform(0, 6))
        n, cap = cull_scan(kind, 1.0, tab, ax, ay, ta, ta + t_chunk)
        out = np.setdiff1d(np.arange(tab.n_rows), tab.cull.cand[:n])
        if not len(out):
            continue
        for _ in range(20):
            r = delta * math.sqrt(rng.random())
            ang = rng.uniform(0, 2 * math.pi)
            x = [ax + r * math.cos(ang), ay + r * math.sin(ang)]
            if kind == 1:
                x.append(rng.uniform(-math.pi, math.pi))
            t = ta + t_chunk * rng.random()
            A, b = bar.rows_batch(np.array([x]), np.array([t]))
            u = rng.normal(size=A.shape[2])
            u *= min(cap, 50.0) * rng.random() / np.linalg.norm(u)
            slack = A[0, out] @ u - b[0, out]
            assert np.all(slack >= eps * np.linalg.norm(A[0, out], axis=1) * (1 - 1e-9))
            checked += 1
    assert checked > 100


def test_path_discs_without_buckets_are_not_culled():
    """The MPC's horizon discs come without time buckets: their tables carry none, and a
    planner over them runs without culling (nothing computed for it)."""
    from cbfrrt.planning.cbf.safety_filter import SafetyFilter
    from cbfrrt.planning.compiled_steer import compile_steer

    t, x = np.array([0.0, 1.0]), np.array([[0.0, 0.0], [1.0, 0.0]])
    bare = DiscBarrier(PathDiscs([(t, x)], [0.3]), 1.0)
    assert bare.discs.buckets is None and len(bare.kernel_data().cull.p_boff) == 1
    qp = SafetyFilter(-np.ones(2), np.ones(2), closed_form=True)
    assert not compile_steer(SingleIntegrator(2, 0.5), bare, qp, 4).tables[1].cull.on
    known = DiscBarrier(PathDiscs([(t, x)], [0.3], [path_buckets(t, x)]), 1.0)
    assert compile_steer(SingleIntegrator(2, 0.5), known, qp, 4).tables[1].cull.on
