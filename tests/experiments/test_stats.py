"""Wilson score interval against published values (Newcombe 1998, Stat. Med. 17:857, Table I)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cbfrrt.experiments.stats import wilson_interval

# (successes, n) -> 95% Wilson interval, as printed (4 decimals) in Newcombe (1998),
# method 3 ("score method"), plus the textbook 8/10 example (statsmodels gives the same).
KNOWN = {
    (81, 263): (0.2553, 0.3662),
    (15, 148): (0.0624, 0.1605),
    (0, 20): (0.0, 0.1611),
    (1, 29): (0.0061, 0.1718),
    (29, 29): (0.8830, 1.0),
    (8, 10): (0.4902, 0.9433),
}


@pytest.mark.parametrize(("k", "n"), sorted(KNOWN))
def test_known_values(k, n):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(KNOWN[k, n][0], abs=5e-5)
    assert hi == pytest.approx(KNOWN[k, n][1], abs=5e-5)


def test_closed_forms_at_the_ends():
    z = 1.96
    # 0 successes: [0, z^2 / (n + z^2)]; n successes: [n / (n + z^2), 1]
    assert wilson_interval(0, 10) == (0.0, pytest.approx(z * z / (10 + z * z)))
    assert wilson_interval(10, 10) == (pytest.approx(10 / (10 + z * z)), 1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_other_confidence_level():
    lo95, hi95 = wilson_interval(50, 100)
    lo99, hi99 = wilson_interval(50, 100, z=2.5758)
    assert lo99 < lo95 < 0.5 < hi95 < hi99
    assert (lo95, hi95) == (pytest.approx(0.4038, abs=5e-5), pytest.approx(0.5962, abs=5e-5))


@pytest.mark.parametrize(("k", "n", "z"), [(-1, 5, 1.96), (6, 5, 1.96), (1, -1, 1.96),
                                           (1.5, 5, 1.96), (1, 5, 0.0), (1, 5, math.nan)])
def test_bad_arguments(k, n, z):
    with pytest.raises(ValueError):
        wilson_interval(k, n, z)


@given(st.integers(1, 10_000).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
def test_properties(kn):
    k, n = kn
    lo, hi = wilson_interval(k, n)
    assert 0.0 <= lo <= k / n <= hi <= 1.0
    assert lo < hi
    # symmetric under success <-> failure
    lo2, hi2 = wilson_interval(n - k, n)
    assert lo == pytest.approx(1.0 - hi2, abs=1e-12)
    assert hi == pytest.approx(1.0 - lo2, abs=1e-12)
    # more trials at the same proportion give a narrower interval
    lo4, hi4 = wilson_interval(4 * k, 4 * n)
    assert hi4 - lo4 < hi - lo
