"""Intervals for success rates: the run writes them into each cell's metrics, the report into its tables."""

from __future__ import annotations

import math


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default). n=0 gives (0, 1)."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, {n}], got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def newcombe_interval(s1: int, n1: int, s2: int, n2: int, z: float = 1.959964) -> tuple[float, float]:
    """Interval of the difference of two proportions (s1/n1 - s2/n2) from their Wilson
    intervals (Newcombe's hybrid score method): honest where a bootstrap has no spread to
    resample, as when every episode of both sides agrees."""
    p1, p2 = s1 / n1, s2 / n2
    _, lo, hi = mover_difference((p1, *wilson_interval(s1, n1, z)), (p2, *wilson_interval(s2, n2, z)))
    return lo, hi


def mover_difference(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """a minus b, each given as (estimate, lo, hi), with the interval recovered from the two
    intervals (MOVER; Newcombe's method is its Wilson case). It treats a and b as
    independent, so it is wide where they are correlated: the fallback where a paired
    bootstrap has nothing to resample."""
    d = a[0] - b[0]
    return d, d - math.hypot(a[0] - a[1], b[2] - b[0]), d + math.hypot(a[2] - a[0], b[0] - b[1])


def bootstrap_mean_ci(groups, n_boot: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """Mean and bootstrap interval of a nested average: ``groups`` is a list (e.g. tasks) of
    lists (e.g. seeds) of 0/1 episode arrays. The statistic averages episodes, then seeds,
    then tasks, so each counts equally at its level; episodes are resampled within their
    seed. Returns (mean, lo, hi); an empty input gives NaNs."""
    import numpy as np

    point, boots = _nested_bootstrap(groups, n_boot, np.random.default_rng(seed))
    return _interval(point, boots, level)


def bootstrap_delta_ci(groups_a, groups_b, n_boot: int = 2000, level: float = 0.95,
                       seed: int = 0) -> tuple[float, float, float]:
    """Difference of two nested averages (a minus b, each as :func:`bootstrap_mean_ci`)
    and its bootstrap interval, each side resampled on its own. Returns (delta, lo, hi);
    an empty side gives NaNs."""
    import numpy as np

    rng = np.random.default_rng(seed)
    point_a, boots_a = _nested_bootstrap(groups_a, n_boot, rng)
    point_b, boots_b = _nested_bootstrap(groups_b, n_boot, rng)
    return _interval(point_a - point_b, boots_a - boots_b, level)


def _nested_bootstrap(groups, n_boot: int, rng):
    """The nested average of ``groups`` and ``n_boot`` resamples of it (NaNs when empty)."""
    import numpy as np

    groups = [[np.asarray(e, dtype=float) for e in g if len(e)] for g in groups]
    groups = [g for g in groups if g]
    if not groups:
        return float("nan"), np.full(n_boot, np.nan)
    point = float(np.mean([np.mean([e.mean() for e in g]) for g in groups]))
    boots = np.zeros(n_boot)
    for g in groups:
        per_seed = np.stack([e[rng.integers(0, len(e), (n_boot, len(e)))].mean(1) for e in g])
        boots += per_seed.mean(0)
    return point, boots / len(groups)


def _interval(point: float, boots, level: float) -> tuple[float, float, float]:
    import numpy as np

    if np.isnan(boots).any():
        return float("nan"), float("nan"), float("nan")
    alpha = (1 - level) / 2
    return point, float(np.quantile(boots, alpha)), float(np.quantile(boots, 1 - alpha))
