import math

import numpy as np
import pytest
from scipy import optimize

from cranebench.stats import (
    Z95,
    _ratio_score,
    holm,
    mcnemar_exact,
    mean_interval,
    paired_counts,
    paired_difference_interval,
    paired_mean_difference,
    retention_score_interval,
    wilson_interval,
)


def _pairs(n11, n10, n01, n00):
    """Paired boolean arrays (a, b) with the given 2x2 table: both, only a, only b, neither."""
    counts = (n11, n10, n01, n00)
    return np.repeat([True, True, False, False], counts), np.repeat([True, False, True, False], counts)


def test_wilson_hand_checked():
    # 8/10: textbook Wilson 95% interval (0.490, 0.943).
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.7225, abs=1e-4)
    assert all(np.isnan(wilson_interval(0, 0)))


def test_wilson_contains_the_estimate_and_ends_exactly_at_0_and_1():
    """A figure's error bars are estimate minus the ends; rounding once put the lower end 7e-18
    above 0 of 50, a negative bar, and the suite's report crashed on it."""
    for n in range(1, 201):
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert lo <= k / n <= hi


def test_paired_counts():
    a, b = _pairs(3, 2, 1, 4)
    assert paired_counts(a, b) == (3, 2, 1, 4)
    assert paired_counts(a.astype(int), b.astype(float)) == (3, 2, 1, 4)
    with pytest.raises(ValueError, match="same 1-D shape"):
        paired_counts(a, b[:3])


def test_retention_score_interval_hand_checked():
    z2 = Z95 ** 2
    # The case, scripted on the slope: 60/60 nominal, 55/60 perturbed. With no nominal
    # failure the lower bound is Wilson's for 55/60, and above the point the score equation is
    # (60 t - 55)^2 = z^2 (60 t - 55), so the upper bound is (55 + z^2) / 60.
    r, lo, hi = retention_score_interval(*_pairs(55, 0, 5, 0))
    assert r == pytest.approx(55 / 60)
    assert lo == pytest.approx(wilson_interval(55, 60)[0], abs=1e-8)
    assert hi == pytest.approx((55 + z2) / 60, abs=1e-8)
    # Identical runs of 60 successes: not the point [1, 1] of a bootstrap, but
    # [60 / (60 + z^2), 1 + z^2 / 60] (Wilson's lower bound for 60/60; above 1, Z = -sqrt(60 (t - 1))).
    r, lo, hi = retention_score_interval(*_pairs(60, 0, 0, 0))
    assert r == 1.0
    assert lo == pytest.approx(60 / (60 + z2), abs=1e-8) and hi == pytest.approx(1 + z2 / 60, abs=1e-8)
    # No perturbed success: the interval starts at 0; no nominal success: undefined.
    r, lo, hi = retention_score_interval(*_pairs(0, 0, 5, 5))
    assert r == 0.0 and lo == 0.0 and 0.5 < hi < 1
    assert all(np.isnan(retention_score_interval(*_pairs(0, 3, 0, 7))))
    with pytest.raises(ValueError, match="same 1-D shape"):
        retention_score_interval(np.ones(4, bool), np.ones(3, bool))


def test_ratio_score_is_the_score_test_of_the_constrained_fit():
    # At ratio 1 the statistic is McNemar's (n10 - n01) / sqrt(n10 + n01).
    assert _ratio_score(1.0, 30, 10, 20, 40) == pytest.approx((10 - 20) / math.sqrt(30))
    # Elsewhere it is (p_a - t p_b) / sd, the variance taken at the maximum-likelihood fit under
    # p_a = t p_b: checked against a numerical fit of the multinomial.
    counts = np.array([30, 10, 20, 40])  # n11, n10, n01, n00
    n = counts.sum()
    for t in (0.6, 0.8, 1.3):
        def nll(x, t=t):  # x = (p11, p01); p10 follows from the constraint, p00 from the sum
            p11, p01 = x
            p = np.array([p11, (t - 1) * p11 + t * p01, p01, 1 - t * p11 - (1 + t) * p01])
            return np.inf if np.any(p <= 0) else -float(counts @ np.log(p))

        fit = optimize.minimize(nll, x0=[0.3, 0.2], method="Nelder-Mead",
                                options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 4000})
        p11, p01 = fit.x
        var = t * ((t - 1) * p11 + (1 + t) * p01)  # Var(X_a - t X_b) under the constraint
        expected = (counts[0] + counts[1] - t * (counts[0] + counts[2])) / math.sqrt(n * var)
        assert _ratio_score(t, *counts) == pytest.approx(expected, rel=1e-5)


def _coverage(n, cells, truth, interval, samples, seed):
    """Share of `samples` simulated paired samples of size n (2x2 cell probabilities `cells`) whose
    interval holds `truth`; tables that repeat are computed once."""
    rng = np.random.default_rng(seed)
    cache = {}
    hits = 0
    for counts in map(tuple, rng.multinomial(n, cells, size=samples)):
        if counts not in cache:
            _, lo, hi = interval(*_pairs(*counts))
            cache[counts] = lo <= truth <= hi
        hits += cache[counts]
    return hits / samples


def _cells(nominal, retention, only_perturbed):
    """(p11, p10, p01, p00) with P(nominal success) = `nominal` and P(perturbed) = retention x nominal."""
    p11 = retention * nominal - only_perturbed
    return np.array([p11, only_perturbed, nominal - p11, 1 - nominal - only_perturbed])


# n = 60 episodes, the case; 500 simulated samples each (binomial s.e. of a 95% coverage: 0.01).
# The exact coverage, by enumerating every 2x2 table of 60 pairs, is given beside each case. At
# retention 0.98 the few discordant pairs make the interval conservative (like any interval of
# discrete data), so there only the lower side is held to 95%.
COVERAGE_CASES = {
    "nominal 100%, retention 0.95": (_cells(1.0, 0.95, 0.0), 0.970, False),
    "nominal 99%, retention 0.95": (_cells(0.99, 0.95, 0.005), 0.956, False),
    "nominal 98%, retention 0.98": (_cells(0.98, 0.98, 0.005), 0.996, True),
    "nominal 95%, retention 0.70": (_cells(0.95, 0.70, 0.02), 0.947, False),
}


@pytest.mark.parametrize("case", COVERAGE_CASES)
def test_retention_interval_keeps_its_coverage_at_the_boundary(case):
    # The paired percentile bootstrap it replaces covered 0.77 at "nominal 98%, retention 0.98"
    # (300 simulated samples; BCa 0.75), since most resamples of 60 near-perfect pairs are degenerate.
    cells, exact, conservative = COVERAGE_CASES[case]
    truth = cells[:2].sum() / (cells[0] + cells[2])
    coverage = _coverage(60, cells, truth, retention_score_interval, samples=500, seed=1)
    assert coverage >= 0.95 - 0.03 if conservative else abs(coverage - 0.95) <= 0.03, coverage
    assert abs(coverage - exact) <= 0.03, coverage


def test_paired_difference_interval():
    z2 = Z95 ** 2
    d, lo, hi = paired_difference_interval(*_pairs(60, 0, 0, 0))  # identical runs: +-z^2 / (n + z^2)
    assert d == 0.0 and lo == pytest.approx(-z2 / (60 + z2), abs=1e-8) and hi == pytest.approx(z2 / (60 + z2), abs=1e-8)
    # Its test at 0 is McNemar's asymptotic one: 0 lies on the bound where |n10 - n01| / sqrt(n10 + n01) = z.
    d, lo, hi = paired_difference_interval(*_pairs(50, 0, 5, 5))
    assert d == pytest.approx(-5 / 60) and lo < d < hi < 0  # 5 / sqrt(5) = 2.24 > z: 0 excluded
    d, lo, hi = paired_difference_interval(*_pairs(50, 1, 5, 4))
    assert lo < d < 0 < hi  # 4 / sqrt(6) = 1.63 < z: 0 inside
    # Only `a` succeeds, 10 times: q = (1 - d) / 2, Z = sqrt(10 (1 - d) / (1 + d)), low = (10 - z^2) / (10 + z^2).
    assert paired_difference_interval(*_pairs(0, 10, 0, 0))[1:] == pytest.approx(((10 - z2) / (10 + z2), 1.0))
    # Coverage by simulation, as for retention: a difference of -0.05 near 100% success, and -0.3.
    for nominal, retention, only, samples in ((0.99, 0.95, 0.005, 400), (0.95, 0.70, 0.02, 400)):
        cells = _cells(nominal, retention, only)
        coverage = _coverage(60, cells, cells[1] - cells[2], paired_difference_interval, samples, seed=2)
        assert 0.92 <= coverage <= 0.995, coverage


def test_mcnemar_exact_hand_checked():
    assert mcnemar_exact(*_pairs(55, 0, 5, 0)) == pytest.approx(2 / 2 ** 5)  # the 0.0625
    assert mcnemar_exact(*_pairs(20, 1, 9, 3)) == pytest.approx(2 * (1 + 10) / 2 ** 10)
    assert mcnemar_exact(*_pairs(20, 9, 1, 3)) == mcnemar_exact(*_pairs(20, 1, 9, 3))
    assert mcnemar_exact(*_pairs(20, 0, 0, 3)) == 1.0  # no discordant pair
    assert mcnemar_exact(*_pairs(20, 4, 4, 3)) == pytest.approx(1.0)


def test_holm_hand_checked():
    # Sorted: 0.005 x 4 = 0.02, 0.01 x 3 = 0.03, 0.03 x 2 = 0.06, 0.04 x 1 -> 0.06 (step-down maximum).
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(holm([0.01, np.nan, 0.02]), [0.02, np.nan, 0.02])  # nan: not a test
    np.testing.assert_allclose(holm([0.5, 0.9]), [1.0, 1.0])  # capped at 1
    assert holm([]).shape == (0,)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        holm([0.1, 1.5])


def test_mean_interval_and_paired_difference_hand_checked():
    # 1, 2, 3, 4: mean 2.5, s = 1.2910, t(3, 0.975) = 3.1824 -> 2.5 -+ 2.0543.
    m, lo, hi = mean_interval([1, 2, 3, 4])
    assert m == 2.5 and lo == pytest.approx(0.44574, abs=1e-5) and hi == pytest.approx(4.55426, abs=1e-5)
    assert mean_interval([3.0, 3.0]) == (3.0, 3.0, 3.0)
    m, lo, hi = mean_interval([7.0])
    assert m == 7.0 and math.isnan(lo) and math.isnan(hi)
    assert all(math.isnan(x) for x in mean_interval([]))
    # Differences 1, 2, 2: mean 5/3, s = 0.5774, t(2, 0.975) = 4.3027 -> 5/3 -+ 1.4342; t = 5, p = 0.0377.
    d, lo, hi, p = paired_mean_difference([1, 2, 3], [0, 0, 1])
    assert d == pytest.approx(5 / 3) and lo == pytest.approx(0.23245, abs=1e-5) and hi == pytest.approx(3.10088, abs=1e-5)
    assert p == pytest.approx(0.037750, abs=1e-6)
    assert paired_mean_difference([1, 2], [1, 2])[1:] == (0.0, 0.0, 1.0)
    assert math.isnan(paired_mean_difference([1.0], [0.0])[3])
