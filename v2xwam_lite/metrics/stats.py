"""Bootstrap statistics: one resampling of the samples with replacement, and the intervals built on it.

:func:`bootstrap` is the one percentile bootstrap of the package: ``resamples`` draws of ``n``
sample indices with replacement from ``numpy.random.default_rng(seed)``
(:func:`resample_indices`), a statistic recomputed on each draw, and the (1 - level) / 2 and
(1 + level) / 2 quantiles of its finite values (:func:`percentile_interval`). Two uses call it:
:func:`bootstrap_ci`, the mean of per-episode values of the closed loop, and
:func:`paired_bootstrap`, the change of a split metric between two models scored on the same
samples (:class:`~v2xwam_lite.metrics.protocol.SampleTallies`), used by the ablation suite.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np


def resample_indices(n: int, resamples: int, seed: int = 0) -> np.ndarray:
    """(resamples, n) int64: each row ``n`` indices into ``range(n)`` drawn with replacement.

    The whole matrix comes from one ``numpy.random.default_rng(seed)``, row after row, so a
    seed names the same draws whatever the statistic.
    """
    n, resamples = int(n), int(resamples)
    if n < 1:
        raise ValueError(f"resample_indices: n={n}; there are no samples to resample")
    if resamples < 1:
        raise ValueError(f"resample_indices: resamples={resamples}; draw at least one resample")
    return np.random.default_rng(seed).integers(0, n, (resamples, n))


def percentile_interval(draws, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): the (1 - level) / 2 and (1 + level) / 2 quantiles of each statistic's finite draws.

    Args:
        draws: (R,) or (R, K) values of K statistics over R resamples.
        level: the interval's coverage, in (0, 1].
    Returns:
        (lo, hi), each of shape ``draws.shape[1:]``; nan for a statistic without a finite draw.
    """
    if not 0.0 < level <= 1.0:
        raise ValueError(f"percentile_interval: level={level} must lie in (0, 1] (0.95 for 95 %)")
    draws = np.asarray(draws, dtype=np.float64)
    if draws.ndim not in (1, 2):
        raise ValueError(f"percentile_interval: draws has shape {draws.shape}, expected (R,) or (R, K)")
    columns = draws.reshape(len(draws), -1)
    lo, hi = np.full(columns.shape[1], math.nan), np.full(columns.shape[1], math.nan)
    for j in range(columns.shape[1]):
        d = columns[:, j][np.isfinite(columns[:, j])]
        if len(d):
            lo[j], hi[j] = np.quantile(d, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return lo.reshape(draws.shape[1:]), hi.reshape(draws.shape[1:])


def bootstrap(statistic: Callable, n: int, resamples: int = 1000, seed: int = 0, level: float = 0.95,
              vectorized: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Percentile bootstrap of ``statistic`` over ``n`` samples.

    Args:
        statistic: sample indices (repeats allowed) -> a float or K floats. With ``vectorized``
            it takes an (R, n) index matrix and returns (R,) or (R, K) values, one per row.
        n: the number of samples. resamples, seed: the draws of :func:`resample_indices`.
        level: the interval's coverage (:func:`percentile_interval`).
    Returns:
        (value, lo, hi): the statistic on the samples themselves and its interval, each a float64
        array of the statistic's shape (0-d for a float).
    """
    idx = resample_indices(n, resamples, seed)
    if vectorized:
        draws = np.asarray(statistic(idx), dtype=np.float64)
        value = np.asarray(statistic(np.arange(n)[None]), dtype=np.float64)[0]
    else:
        draws = np.stack([np.asarray(statistic(row), dtype=np.float64) for row in idx])
        value = np.asarray(statistic(np.arange(n)), dtype=np.float64)
    lo, hi = percentile_interval(draws, level)
    return value, lo, hi


def bootstrap_ci(values, level: float = 0.95, n_boot: int = 2000, seed: int = 0) -> tuple:
    """(mean, low, high): the mean of the finite values and its percentile bootstrap interval.

    ``n_boot`` resamples of the values with replacement, drawn from ``default_rng(seed)``; the
    interval is the (1 - level) / 2 and (1 + level) / 2 quantiles of the resampled means. No finite
    value: NaNs.
    """
    v = np.array([float(a) for a in values if a is not None and np.isfinite(float(a))])
    if not v.size:
        return math.nan, math.nan, math.nan
    mean, lo, hi = bootstrap(lambda idx: v[idx].mean(1), v.size, n_boot, seed, level, vectorized=True)
    return float(mean), float(lo), float(hi)


def paired_bootstrap(base, other, metric: str, resamples: int = 1000, seed: int = 0, level: float = 0.95,
                     idx=None) -> dict:
    """Change of ``metric`` from ``base`` to ``other`` on the same samples, with a bootstrap interval.

    ``base`` and ``other`` are :class:`~v2xwam_lite.metrics.protocol.SampleTallies` of the same
    samples in the same order (same ids), or equally long lists of them (one pair per seed: the
    change is then the mean over the pairs). Each resample draws samples with replacement (from
    ``idx``, a subset given as indices or a boolean mask, when given), the same draw for every
    model, and recomputes each model's metric as the split metric is computed (ratios of sums),
    so the interval is that of the (seed-mean) difference of paired split-level metrics.

    ``metric``: one metric name, or several (one resampling for all; a dict per name is returned).

    Returns:
        {"change": other - base on the samples themselves, "lo", "hi": the percentile interval at
        ``level``, "resamples", "samples"}; nan where the metric is undefined on the samples.
    """
    bases = base if isinstance(base, (list, tuple)) else [base]
    others = other if isinstance(other, (list, tuple)) else [other]
    if len(bases) != len(others) or not bases:
        raise ValueError(f"paired_bootstrap: {len(bases)} base and {len(others)} other tallies; pair them")
    if any(t.ids != bases[0].ids for t in bases + others):
        raise ValueError("paired_bootstrap: the tallies do not hold the same samples in the same order")
    pool = np.arange(len(bases[0])) if idx is None else np.asarray(idx)
    if pool.dtype == bool:
        pool = np.flatnonzero(pool)
    if not len(pool):
        raise ValueError("paired_bootstrap: no sample to resample (empty tallies, or idx selects none)")
    names = (metric,) if isinstance(metric, str) else tuple(metric)

    def change(pick) -> np.ndarray:
        tables = [(b.table(pool[pick]), o.table(pool[pick])) for b, o in zip(bases, others)]
        return np.asarray([np.mean([to[m] - tb[m] for tb, to in tables]) for m in names])

    full, lo, hi = bootstrap(change, len(pool), resamples, seed, level)
    out = {m: {"change": float(full[j]), "lo": float(lo[j]), "hi": float(hi[j]), "resamples": int(resamples),
               "samples": int(len(pool))} for j, m in enumerate(names)}
    return out[metric] if isinstance(metric, str) else out
