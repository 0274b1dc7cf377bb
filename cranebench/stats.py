"""Statistics as small pure functions over documented array shapes."""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (nan, nan) for n = 0."""
    if n <= 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired_bootstrap_retention(perturbed: np.ndarray, nominal: np.ndarray, n_boot: int = 2000,
                               seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """Retention = mean(perturbed) / mean(nominal) with a paired percentile bootstrap interval.

    `perturbed` and `nominal` are boolean (or 0/1) arrays of shape (n,), aligned so that index i
    is the same episode (same seed, log placement and start state) under both conditions; the
    bootstrap resamples episodes, keeping the pairs together. Resamples with no nominal success
    are dropped. Returns (retention, low, high); nan where undefined.
    """
    a = np.asarray(perturbed, dtype=float)
    b = np.asarray(nominal, dtype=float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired arrays must have the same 1-D shape, got {a.shape} and {b.shape}")
    if len(a) == 0 or b.sum() == 0:
        return (math.nan, math.nan, math.nan)
    point = a.mean() / b.mean()
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), size=(n_boot, len(a)))
    num, den = a[idx].mean(axis=1), b[idx].mean(axis=1)
    ok = den > 0
    ratios = num[ok] / den[ok]
    alpha = (1 - level) / 2
    lo, hi = np.quantile(ratios, [alpha, 1 - alpha])
    return (float(point), float(lo), float(hi))
