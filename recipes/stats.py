"""Intervals for success rates: one run's binomial interval, and the median over seeds'.

A re-evaluated policy's success rate is ``k`` successes in ``n`` independent episodes; its
uncertainty is binomial (:func:`wilson_interval`). The report's headline is the median over seeds
of such rates; :func:`bootstrap_median_interval` resamples both levels (which seeds, then which
episodes of each seed), so it widens with few seeds and with few episodes.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import binomtest

__all__ = ["wilson_interval", "bootstrap_median_interval"]


def wilson_interval(successes: int, n: int, *, level: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval (95 % by default) of a binomial proportion ``successes / n``
    (:func:`scipy.stats.binomtest`, ``proportion_ci(method="wilson")``)."""
    if n <= 0 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: need 0 <= successes <= n and n > 0, got {successes}, {n}.")
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=level, method="wilson")
    return float(ci.low), float(ci.high)


def bootstrap_median_interval(
    rates: list[float], episodes: list[int], *, level: float = 0.95, resamples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Interval of the median over seeds of per-seed success rates, by a two-level bootstrap.

    Each resample draws the seeds with replacement, then each drawn seed's success rate from its
    Jeffreys posterior ``Beta(k + 1/2, n - k + 1/2)`` (``k`` successes in ``n = episodes``; unlike a
    binomial redraw around ``k / n`` it does not collapse to a point when a seed succeeded on all or
    none of its episodes), and takes the median of the resampled rates. With few seeds (2-3) the
    interval reflects those seeds' spread and their episode noise; it cannot say how far another
    seed would fall. Seeded: the same inputs give the same interval.
    """
    if not rates or len(rates) != len(episodes):
        raise ValueError(f"bootstrap_median_interval: need one episode count per rate, got {rates}, {episodes}.")
    p, n = np.asarray(rates, dtype=float), np.asarray(episodes, dtype=int)
    if (n <= 0).any() or ((p < 0) | (p > 1)).any():
        raise ValueError(f"bootstrap_median_interval: rates must be in [0, 1] and episodes > 0, got {rates}, {episodes}.")
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(p), size=(resamples, len(p)))
    k = np.rint(p * n)
    resampled = rng.beta(k[pick] + 0.5, n[pick] - k[pick] + 0.5)
    medians = np.median(resampled, axis=1)
    lo, hi = np.quantile(medians, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)
