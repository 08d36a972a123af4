"""The bootstrap of metrics/stats.py: one resampling, percentile intervals, its two uses."""
from __future__ import annotations

import math

import numpy as np
import pytest

from v2xwam_lite import closedloop, metrics
from v2xwam_lite.metrics import stats


class Scores:
    """Per-sample scores with the interface paired_bootstrap reads: ids, and table(idx) -> {"m": mean}."""

    def __init__(self, values):
        self.values = np.asarray(values, dtype=np.float64)
        self.ids = [(str(i),) for i in range(len(self.values))]

    def __len__(self) -> int:
        return len(self.values)

    def table(self, idx) -> dict:
        return {"m": float(self.values[np.asarray(idx)].mean())}


def test_resample_indices_are_one_seeded_stream_of_draws_with_replacement():
    idx = stats.resample_indices(7, 50, seed=3)
    assert idx.shape == (50, 7) and idx.min() >= 0 and idx.max() <= 6
    assert np.array_equal(idx, stats.resample_indices(7, 50, seed=3))
    rng = np.random.default_rng(3)                            # row after row from default_rng(seed)
    assert np.array_equal(idx, np.stack([rng.integers(0, 7, 7) for _ in range(50)]))
    assert not np.array_equal(idx, stats.resample_indices(7, 50, seed=4))
    with pytest.raises(ValueError, match="n=0"):
        stats.resample_indices(0, 10)
    with pytest.raises(ValueError, match="resamples=0"):
        stats.resample_indices(5, 0)


def test_percentile_interval_of_0_to_100_is_2_5_and_97_5_and_skips_non_finite_draws():
    draws = np.arange(101.0)                                   # linear quantiles: q * 100
    lo, hi = stats.percentile_interval(draws, 0.95)
    assert lo == pytest.approx(2.5, abs=1e-12) and hi == pytest.approx(97.5, abs=1e-12)
    lo, hi = stats.percentile_interval(np.concatenate([draws, [math.nan, math.inf, -math.inf]]), 0.9)
    assert lo == pytest.approx(5.0, abs=1e-12) and hi == pytest.approx(95.0, abs=1e-12)
    cols = np.stack([draws, 2 * draws, np.full(101, math.nan)], 1)   # (R, K): one interval per column
    lo, hi = stats.percentile_interval(cols, 0.95)
    assert lo.shape == hi.shape == (3,)
    assert lo[:2] == pytest.approx([2.5, 5.0]) and hi[:2] == pytest.approx([97.5, 195.0])
    assert math.isnan(lo[2]) and math.isnan(hi[2])
    with pytest.raises(ValueError, match="level=95"):
        stats.percentile_interval(draws, 95)


def test_a_constant_statistic_or_constant_data_has_a_zero_width_interval():
    value, lo, hi = stats.bootstrap(lambda idx: 4.0, 9, resamples=30)
    assert (float(value), float(lo), float(hi)) == (4.0, 4.0, 4.0)
    assert stats.bootstrap_ci([2.5] * 10) == (2.5, 2.5, 2.5)
    assert stats.bootstrap_ci([7.0]) == (7.0, 7.0, 7.0)                # one value: every resample is it
    assert all(math.isnan(v) for v in stats.bootstrap_ci([None, math.nan, math.inf]))


def test_bootstrap_of_a_vector_statistic_and_its_vectorized_form_agree():
    v = np.array([0.0, 1.0, 3.0, 4.0, 10.0])
    one = stats.bootstrap(lambda idx: v[idx].mean(), v.size, resamples=200, seed=5)
    vec = stats.bootstrap(lambda idx: v[idx].mean(1), v.size, resamples=200, seed=5, vectorized=True)
    assert [float(x) for x in one] == [float(x) for x in vec]
    assert float(one[0]) == 3.6 and 0.0 <= float(one[1]) <= 3.6 <= float(one[2]) <= 10.0
    # K statistics from one resampling: the mean and twice the mean keep their factor 2
    value, lo, hi = stats.bootstrap(lambda idx: [v[idx].mean(), 2 * v[idx].mean()], v.size, 100, seed=1)
    assert value.shape == lo.shape == (2,) and value[1] == 2 * value[0]
    assert lo[1] == 2 * lo[0] and hi[1] == 2 * hi[0]


def test_bootstrap_ci_is_the_bootstrap_of_the_mean_of_the_finite_values():
    v = [0.5, 2.0, None, 3.5, math.nan, 8.0]
    finite = np.array([0.5, 2.0, 3.5, 8.0])
    mean, lo, hi = stats.bootstrap_ci(v, n_boot=300, seed=2)
    ref = stats.bootstrap(lambda idx: finite[idx].mean(), 4, resamples=300, seed=2)
    assert mean == 3.5 and (mean, lo, hi) == tuple(float(x) for x in ref)


def test_paired_bootstrap_resamples_the_same_draws_for_both_models():
    base = Scores([1.0, 2.0, 3.0, 4.0])                         # means of 4 integers: exact in binary
    offset = Scores(base.values + 2.0)                          # every sample 2 worse: change 2, no width
    res = stats.paired_bootstrap(base, offset, "m", resamples=100, seed=0)
    assert res == {"change": 2.0, "lo": 2.0, "hi": 2.0, "resamples": 100, "samples": 4}
    # against a zero model the change is the other model's mean: the bootstrap of that mean
    gains = Scores([0.0, 1.0, 1.0, 4.0, 9.0, 3.0])
    res = stats.paired_bootstrap(Scores(np.zeros(6)), gains, "m", resamples=80, seed=4)
    ref = stats.bootstrap(lambda idx: gains.values[idx].mean(), 6, resamples=80, seed=4)
    assert (res["change"], res["lo"], res["hi"]) == tuple(float(x) for x in ref)
    # a mask picks the subset the draws come from
    half = stats.paired_bootstrap(base, offset, ["m"], resamples=10, idx=np.arange(4) < 2)["m"]
    assert half["samples"] == 2 and half["change"] == 2.0 and half["lo"] == half["hi"] == 2.0
    with pytest.raises(ValueError, match="no sample"):
        stats.paired_bootstrap(base, offset, "m", idx=np.zeros(4, bool))
    with pytest.raises(ValueError, match="pair them"):
        stats.paired_bootstrap([base, base], [offset], "m")


def test_both_uses_share_the_one_implementation():
    assert closedloop.bootstrap_ci is stats.bootstrap_ci is metrics.bootstrap_ci
    assert metrics.paired_bootstrap is stats.paired_bootstrap
