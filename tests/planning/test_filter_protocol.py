"""The one safety-filter interface (:class:`cbfrrt.planning.cbf.safety_filter.CBFFilter`): every
filter satisfies it, the obstacles passed to a call give the answer the old style (the
barrier swapped into the filter before the call) gave, and the noisy-obstacle
perturbation composes with each filter through it."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from cbfrrt.control.mobile.lookahead_filter import LookaheadSafetyFilter
from cbfrrt.control.mobile.tracking import UnicycleSafetyFilter
from cbfrrt.experiments.bench.robustness import NoisyFilter
from cbfrrt.planning.cbf.barriers import BarrierStack, BoxBarrier
from cbfrrt.planning.cbf.safety_filter import CBFFilter, SafetyFilter
from cbfrrt.planning.mobile.barriers import DiscBarrier
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscUnion

K = 2.0


def _discs(seed: int, n: int = 4, grow: float = 0.0) -> ConstantVelocityDiscs:
    rng = np.random.default_rng(seed)
    return ConstantVelocityDiscs(rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(-0.4, 0.4, (n, 2)),
                                 rng.uniform(0.2, 0.5, n) + grow)


def _barriers(seed: int):
    """A compiled-path barrier (constant-velocity discs: circles and other robots) and a
    numpy-path one (discs and a box)."""
    circles, others = _discs(seed), _discs(seed + 100, 2)
    return [DiscBarrier(DiscUnion([circles, others]), K),
            BarrierStack([DiscBarrier(circles, K), BoxBarrier(np.array([-3.0, -3.0]),
                                                              np.array([3.0, 3.0]), K)])]


def _chassis(barrier):
    return UnicycleSafetyFilter(barrier, v_max=1.0, omega_max=2.0)


def _lookahead(barrier):
    return LookaheadSafetyFilter(barrier, 0.1, v_max=1.0, omega_max=2.0, dt=0.02)


EXECUTION = [_chassis, _lookahead]


def _cases(seed: int, n: int = 30):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield (float(rng.uniform(0, 2)), np.array([*rng.uniform(-2, 2, 2), rng.uniform(-3, 3)]),
               (float(rng.uniform(-1.2, 1.2)), float(rng.uniform(-2.5, 2.5))))


@pytest.mark.parametrize("make", EXECUTION)
def test_execution_filters_satisfy_the_protocol(make):
    assert isinstance(make(_barriers(0)[0]), CBFFilter)
    assert isinstance(SafetyFilter([-1.0, -1.0], [1.0, 1.0], closed_form=True), CBFFilter)
    assert isinstance(NoisyFilter(make(_barriers(0)[0]), 0.05, np.random.default_rng(0)),
                      CBFFilter)
    assert not isinstance(object(), CBFFilter)


@pytest.mark.parametrize("make", EXECUTION)
@pytest.mark.parametrize("which", [0, 1])
def test_barrier_passed_in_equals_barrier_swapped_in(make, which):
    """The same filter answering calls with the barrier as an argument, and one with the
    barrier assigned before each call (what control/mobile/mpc_steps.py did), agree bit for bit:
    commands, statuses and the recorded results; the filter's own barrier is untouched."""
    default = DiscBarrier(_discs(99, 1), K)
    passed, swapped = make(default), make(default)
    for n, (t, pose, (v, w)) in enumerate(_cases(which)):
        bar = _barriers(n)[which]
        u, status = passed.apply(t, pose, (v, w), bar)
        swapped.barrier = bar
        v_old, w_old, status_old = swapped.filter(t, pose, v, w)
        assert (float(u[0]), float(u[1]), status) == (v_old, w_old, status_old)
        assert passed.filter(t, pose, v, w, bar) == (v_old, w_old, status_old)
        assert passed.barrier is default
        assert passed.last.status is swapped.last.status
        np.testing.assert_array_equal(passed.last.u, swapped.last.u)
    # ``passed`` answered every case twice (apply, then filter)
    assert getattr(passed, "recovered", 0) == 2 * getattr(swapped, "recovered", 0)


def test_safety_filter_apply_is_solve_on_the_barrier_rows():
    qp, ref = (SafetyFilter([-1.0, -1.0], [1.0, 1.0], closed_form=True) for _ in range(2))
    for n, (t, pose, u_ref) in enumerate(_cases(5)):
        bar = _barriers(n)[n % 2]
        x = pose[:2]
        u, status = qp.apply(t, x, np.array(u_ref), bar)
        res = ref.solve(np.array(u_ref), *bar.rows(x, t))
        assert status is res.status
        np.testing.assert_array_equal(u, res.u)


def _noisy_barrier(bar, nominal, sigma, rng):
    seen = ConstantVelocityDiscs(nominal.centers + rng.normal(0.0, sigma, nominal.centers.shape),
                                 nominal.velocities, nominal.radii)
    parts = [seen, *bar.discs.parts[1:]] if isinstance(bar.discs, DiscUnion) else [seen]
    return DiscBarrier(DiscUnion(parts) if isinstance(bar.discs, DiscUnion) else seen, bar.k)


@pytest.mark.parametrize("make", EXECUTION)
@pytest.mark.parametrize("mpc_style", [False, True])
def test_noisy_filter_composes_with_each_filter(make, mpc_style):
    """NoisyFilter over a filter answers as the filter does among the circles moved by the
    noise it draws (the other robots, in the MPC's union, seen as they are), the inner
    filter's barrier left as it was."""
    circles, sigma = _discs(7), 0.05
    inner, plain = make(DiscBarrier(circles, K)), make(DiscBarrier(circles, K))
    noisy = NoisyFilter(inner, sigma, np.random.default_rng(3))
    rng = np.random.default_rng(3)
    before = inner.barrier
    for n, (t, pose, (v, w)) in enumerate(_cases(11)):
        if mpc_style:
            bar = DiscBarrier(DiscUnion([circles, _discs(200 + n, 2)]), K)
            got = noisy.apply(t, pose, (v, w), bar)
            got = (float(got[0][0]), float(got[0][1]), got[1])
        else:
            bar = inner.barrier
            got = noisy.filter(t, pose, v, w)
        assert got == plain.filter(t, pose, v, w, _noisy_barrier(bar, circles, sigma, rng))
        assert inner.barrier is before and noisy.barrier is before
        assert noisy.last is inner.last
    assert noisy.recovered == getattr(inner, "recovered", 0)
    assert (noisy.v_max, noisy.omega_max) == (inner.v_max, inner.omega_max)


def test_noisy_filter_keeps_no_hidden_delegation():
    noisy = NoisyFilter(_chassis(DiscBarrier(_discs(1), K)), 0.05, np.random.default_rng(0))
    assert "__getattr__" not in vars(NoisyFilter)
    with pytest.raises(AttributeError):
        noisy.barrier = noisy.barrier  # the obstacles are an argument, not settable state
    with pytest.raises(AttributeError):
        _ = copy.copy(noisy).qp
