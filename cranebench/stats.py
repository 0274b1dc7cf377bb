"""Statistics as small pure functions over documented array shapes.

Paired data throughout: two boolean (or 0/1) arrays of shape (n,) aligned so that index i is the
same episode (same seed, log placement and start state) under both conditions or policies. Their
2x2 table is `paired_counts(a, b) = (n11, n10, n01, n00)`: n10 episodes where only `a` succeeded,
n01 where only `b` did.

Which interval where, and why (each function's docstring gives the details):

- success rate: Wilson score interval;
- retention (ratio of paired success rates): the score interval of Nam & Blackwelder (2002) and
  Tang, Tang & Chan (2003); it does not collapse to a point, nor exclude 1 on the strength of
  discordant pairs it never saw, as resampling does at 100% nominal success;
- paired success difference: Tango's (1998) score interval, whose test at 0 is McNemar's;
- paired test of success: exact McNemar (binomial test on the discordant pairs), corrected over a
  family with Holm's step-down method;
- means of cycle time and energy, and their paired differences: Student t intervals (and the
  paired t test for a p-value that agrees with the interval).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from scipy import optimize
from scipy import stats as sps

Z95 = 1.959963984540054

# Method names, as summary.json, the report and `cranebench compare` record them.
WILSON = "wilson score interval"
RETENTION_SCORE = "score interval for a ratio of paired proportions (Nam & Blackwelder 2002; Tang, Tang & Chan 2003)"
DIFFERENCE_SCORE = "score interval for a difference of paired proportions (Tango 1998)"
MEAN_T = "Student t interval of the mean"
PAIRED_T = "Student t interval of the mean paired difference, with the paired t test"
MCNEMAR = "exact McNemar test (two-sided binomial test on the discordant pairs)"
HOLM = "Holm step-down correction"


def _z(level: float) -> float:
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    return float(sps.norm.ppf(0.5 + level / 2))


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (nan, nan) for n = 0."""
    if n <= 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0 and n successes the interval ends exactly at 0 and 1 (rounding left 7e-18 at 0 of 50).
    lo = 0.0 if successes <= 0 else max(0.0, centre - half)
    hi = 1.0 if successes >= n else min(1.0, centre + half)
    return (lo, hi)


def _paired(a, b) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired arrays must have the same 1-D shape, got {a.shape} and {b.shape}")
    return a, b


def paired_counts(a: ArrayLike, b: ArrayLike) -> tuple[int, int, int, int]:
    """(n11, n10, n01, n00) of paired boolean arrays `a`, `b` of shape (n,): both succeed, only `a`,
    only `b`, neither."""
    a, b = _paired(a, b)
    a, b = a.astype(bool), b.astype(bool)
    return (int(np.sum(a & b)), int(np.sum(a & ~b)), int(np.sum(~a & b)), int(np.sum(~a & ~b)))


# -- retention: ratio of paired proportions -------------------------------------------------
def _ratio_score(theta: float, n11: int, n10: int, n01: int, n00: int) -> float:
    """Score statistic for H0: p_a / p_b = theta (Tang, Tang & Chan 2003, eq. 4).

    Z = (n11 + n10 - theta (n11 + n01)) / sqrt(n (1 + theta) q + (theta - 1)(n - n00)), where q is
    the maximum-likelihood estimate of P(only b succeeds) under H0, the larger root of
    n (1 + theta) q^2 + [(n11 + n01) theta^2 - (n11 + n10 + 2 n01)] q + n01 (1 - theta)(n - n00) / n = 0.
    (Under H0 the estimate of P(neither) is n00 / n; the denominator is n Var(X_a - theta X_b) there.)
    """
    n = n11 + n10 + n01 + n00
    m = n - n00
    a = n * (1 + theta)
    b = (n11 + n01) * theta ** 2 - (n11 + n10 + 2 * n01)
    c = n01 * (1 - theta) * m / n
    q = (-b + math.sqrt(max(b * b - 4 * a * c, 0.0))) / (2 * a)
    num = n11 + n10 - theta * (n11 + n01)
    var = n * (1 + theta) * q + (theta - 1) * m
    if var <= 1e-12 * n:
        return 0.0 if abs(num) <= 1e-9 else math.copysign(math.inf, num)
    return num / math.sqrt(var)


def retention_score_interval(perturbed: ArrayLike, nominal: ArrayLike, level: float = 0.95) -> tuple[float, float, float]:
    """Retention = mean(perturbed) / mean(nominal) over paired episodes, with a score interval.

    The interval is the set of ratios theta that the score test for a ratio of two correlated
    proportions does not reject at 1 - `level` (Nam & Blackwelder 2002, Stat Med 21:689; Tang,
    Tang & Chan 2003, Stat Med 22:1217): the constrained maximum-likelihood estimates have a closed
    form (`_ratio_score`), and the bounds are found by root finding. Returns (retention, low,
    high); nan where no nominal episode succeeded. `high` may exceed 1: a perturbation can help.

    Why this and not a bootstrap: retention is bounded near 1 in this benchmark, where the nominal
    success is 95-100%. A paired bootstrap (percentile or BCa) only resamples the 2x2 table it was
    given: with 60/60 nominal and 55/60 perturbed every resample has nominal success 1, so its
    interval is an interval for 55/60 that ignores the uncertainty of the nominal side and sits
    below 1 ([0.850, 0.983] percentile), and with no discordant pair at all it collapses to [1, 1]
    (BCa is undefined there). The score interval keeps the variance of the hypothesised ratio, not
    the observed one, so it neither collapses nor shrinks at the boundary: identical runs of
    60/60 give [0.940, 1.064], 55/60 against 60/60 gives [0.819, 0.981] (Wilson's lower bound for
    55/60; the bootstrap gave [0.850, 0.983]). At ratio 1 its test is McNemar's asymptotic test,
    so with only 5 discordant pairs it still excludes 1 (asymptotic p 0.025) where the exact
    McNemar p (`mcnemar_exact`) is 0.0625: with few discordant pairs, read the exact p. Its
    coverage at 60 pairs, by enumerating every table, is 0.94-0.98 at retention 0.9-0.97 and
    0.947-0.950 at 0.7, and 0.996 at 0.98 (conservative, as discrete data make it); the percentile
    and BCa bootstraps cover 0.69-0.77 at 0.98 (tests/test_stats.py checks it by simulation).
    """
    z = _z(level)
    n11, n10, n01, n00 = paired_counts(perturbed, nominal)
    if n11 + n01 == 0:
        return (math.nan, math.nan, math.nan)
    counts = (n11, n10, n01, n00)
    point = (n11 + n10) / (n11 + n01)

    def f(theta: float, target: float) -> float:
        return _ratio_score(theta, *counts) - target

    # Z decreases in theta, from +inf at 0 (where the perturbed side has successes) to -inf.
    if n11 + n10 == 0:
        lo = 0.0
    else:
        lo = optimize.brentq(f, 1e-12, point, args=(z,), xtol=1e-10) if f(point, z) < 0 else point
    hi_start = max(point, 1e-9)
    if f(hi_start, -z) <= 0:
        hi = hi_start
    else:
        top = max(2 * hi_start, 2.0)
        while f(top, -z) > 0:
            top *= 2
            if top > 1e9:
                return (float(point), float(lo), math.inf)
        hi = optimize.brentq(f, hi_start, top, args=(-z,), xtol=1e-10)
    return (float(point), float(lo), float(hi))


def paired_difference_interval(a: ArrayLike, b: ArrayLike, level: float = 0.95) -> tuple[float, float, float]:
    """mean(a) - mean(b) over paired episodes with Tango's score interval (Tango 1998, Stat Med
    17:891).

    Inverts Z(d) = (n10 - n01 - n d) / sqrt(n (2 q + d (1 - d))), q the constrained MLE of
    P(only b succeeds) given the difference d, the larger root of
    2n q^2 + [(2n - n10 + n01) d - n10 - n01] q - n01 d (1 - d) = 0. At d = 0 the test is McNemar's,
    and like the retention interval it neither collapses to a point nor undercovers when the
    success rates are near 1 (a Wald interval, or a bootstrap, does both). Returns
    (difference, low, high); nan for n = 0.
    """
    z = _z(level)
    n11, n10, n01, n00 = paired_counts(a, b)
    n = n11 + n10 + n01 + n00
    if n == 0:
        return (math.nan, math.nan, math.nan)
    point = (n10 - n01) / n

    def score(d: float) -> float:
        bq = (2 * n - n10 + n01) * d - n10 - n01
        cq = -n01 * d * (1 - d)
        q = (-bq + math.sqrt(max(bq * bq - 8 * n * cq, 0.0))) / (4 * n)
        num = n10 - n01 - n * d
        var = n * (2 * q + d * (1 - d))
        if var <= 1e-12 * n:
            return 0.0 if abs(num) <= 1e-9 else math.copysign(math.inf, num)
        return num / math.sqrt(var)

    # Z decreases in d, from +inf near -1 to -inf near 1 (where the data allow it).
    eps = 1e-12
    if score(-1 + eps) <= z:
        lo = -1.0
    else:
        lo = optimize.brentq(lambda d: score(d) - z, -1 + eps, point, xtol=1e-12) if point > -1 + eps else -1.0
    if score(1 - eps) >= -z:
        hi = 1.0
    else:
        hi = optimize.brentq(lambda d: score(d) + z, point, 1 - eps, xtol=1e-12) if point < 1 - eps else 1.0
    return (float(point), float(lo), float(hi))


def mcnemar_exact(a: ArrayLike, b: ArrayLike) -> float:
    """Two-sided exact McNemar p-value of paired successes `a` against `b`: the binomial test of
    n10 successes in n10 + n01 discordant pairs at probability 1/2; 1.0 with no discordant pair."""
    _, n10, n01, _ = paired_counts(a, b)
    if n10 + n01 == 0:
        return 1.0
    return float(sps.binomtest(n10, n10 + n01, 0.5).pvalue)


def holm(pvalues: ArrayLike) -> np.ndarray:
    """Holm step-down adjusted p-values, in the order given; reject where adjusted <= alpha.

    p_(i) (the i-th smallest of m) becomes max over j <= i of min(1, (m - j + 1) p_(j)). This
    controls the family-wise error rate at alpha under any dependence between the tests. nan
    entries (tests not done) stay nan and do not count in m.
    """
    p = np.asarray(pvalues, dtype=float)
    if p.ndim != 1:
        raise ValueError(f"p-values must be a 1-D array, got shape {p.shape}")
    if np.any((p < 0) | (p > 1)):
        raise ValueError("p-values must lie in [0, 1]")
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(~np.isnan(p))
    m = len(ok)
    if m == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(scaled)
    return out


# -- means and paired differences of continuous outcomes -----------------------------------------
def mean_interval(x: ArrayLike, level: float = 0.95) -> tuple[float, float, float]:
    """Mean of `x` (shape (n,), e.g. the cycle times of the successful cycles) with a Student t
    interval: mean +- t_{n-1} s / sqrt(n).

    Why t and not a bootstrap: it is exact for normal data and needs no resample count or seed;
    these means are over tens to thousands of successful cycles of a bounded quantity (cycle time
    is capped by the episode limit, energy by the motors), where the t interval's coverage is
    close to nominal, and at a handful of cycles (a policy that mostly fails under a perturbation)
    a bootstrap interval is too narrow, while t widens. Returns (mean, low, high); (nan, nan, nan)
    for n = 0, (mean, nan, nan) for n = 1, and a zero-width interval for constant data.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"x must be a 1-D array, got shape {x.shape}")
    n = len(x)
    if n == 0:
        return (math.nan, math.nan, math.nan)
    mean = float(x.mean())
    if n == 1:
        return (mean, math.nan, math.nan)
    half = float(sps.t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return (mean, mean - half, mean + half)


def paired_mean_difference(a: ArrayLike, b: ArrayLike, level: float = 0.95) -> tuple[float, float, float, float]:
    """mean(a - b) over paired values (shape (n,) each) with its t interval and the two-sided paired
    t test's p-value, which agree: p < 1 - level exactly where the interval excludes 0.

    Returns (difference, low, high, p); p is 1.0 where every difference is 0 and 0.0 where all
    are the same non-zero value; nan where n < 2.
    """
    a, b = _paired(a, b)
    d = a.astype(float) - b.astype(float)
    diff, lo, hi = mean_interval(d, level)
    if len(d) < 2:
        return (diff, lo, hi, math.nan)
    if np.ptp(d) == 0:
        return (diff, lo, hi, 1.0 if diff == 0 else 0.0)
    return (diff, lo, hi, float(sps.ttest_1samp(d, 0.0).pvalue))
