import numpy as np
import pytest

from cranebench.stats import paired_bootstrap_retention, wilson_interval


def test_wilson_hand_checked():
    # 8/10: textbook Wilson 95% interval (0.490, 0.943).
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.7225, abs=1e-4)
    assert all(np.isnan(wilson_interval(0, 0)))


def test_retention_of_identical_runs_is_one():
    a = np.array([1, 1, 0, 1, 0, 1, 1, 1], bool)
    r, lo, hi = paired_bootstrap_retention(a, a)
    assert r == 1.0 and lo == 1.0 and hi == 1.0  # paired: every resample agrees


def test_retention_point_and_interval():
    nominal = np.ones(100, bool)
    perturbed = np.arange(100) % 2 == 0  # half the episodes survive
    r, lo, hi = paired_bootstrap_retention(perturbed, nominal, n_boot=4000)
    assert r == 0.5
    assert 0.38 < lo < 0.5 < hi < 0.62
    assert all(np.isnan(paired_bootstrap_retention(perturbed, np.zeros(100, bool))))
    with pytest.raises(ValueError, match="same 1-D shape"):
        paired_bootstrap_retention(perturbed, nominal[:10])
