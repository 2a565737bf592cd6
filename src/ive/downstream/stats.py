"""The statistics every downstream table carries: intervals on rates, tests between explorers, spread over seeds.

- `wilson(k, n)`: the Wilson score interval of a success rate (Wilson 1927), which stays inside [0, 1] and
  is honest at 0/n and n/n where the normal interval is not.
- `fisher(k1, n1, k2, n2)`: the two-sided Fisher exact test of two rates (SciPy's `fisher_exact`).
- `paired(a, b)`: the differences of two methods over matched seeds (explorer seed x training seed), their
  mean, sd and how many favour each side, and the exact sign-flip (permutation) p-value of the mean.
- `mean_sd(values)`: mean and sample sd over seeds, with the count.

Pure Python + SciPy; knows nothing of what was measured.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass


def wilson(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval (default 95%) of `successes` out of `trials`; (0, 1) when there are none.

    centre = (p + z^2 / 2n) / (1 + z^2 / n), half-width = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n).
    """
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    scale = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / scale
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / scale
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return (low, high)


def fisher(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher exact p-value that two success rates (k1 of n1, k2 of n2) are the same."""
    from scipy.stats import fisher_exact

    if n1 <= 0 or n2 <= 0:
        return 1.0
    return float(fisher_exact([[k1, n1 - k1], [k2, n2 - k2]]).pvalue)


def mean_sd(values: Sequence[float | None]) -> tuple[float | None, float | None, int]:
    """Mean and sample sd (None with fewer than two) of the finite values, and how many there were."""
    present = [float(v) for v in values if isinstance(v, int | float) and math.isfinite(v)]
    if not present:
        return None, None, 0
    mean = sum(present) / len(present)
    if len(present) < 2:
        return mean, None, len(present)
    sd = math.sqrt(sum((v - mean) ** 2 for v in present) / (len(present) - 1))
    return mean, sd, len(present)


@dataclass(frozen=True)
class Paired:
    """Differences a - b over matched seeds: their mean and sd, how many are above / below zero, and the exact
    sign-flip p-value of the mean (two-sided; every sign pattern for up to 16 pairs)."""

    n: int
    mean: float | None
    sd: float | None
    above: int
    below: int
    p: float | None


def paired(a: Sequence[float], b: Sequence[float]) -> Paired:
    """`Paired` differences of two methods' values on the same seeds (a[i] and b[i] share seeds)."""
    if len(a) != len(b):
        raise ValueError(f"paired values need the same seeds: {len(a)} against {len(b)}")
    diffs = [float(x) - float(y) for x, y in zip(a, b, strict=True)]
    if not diffs:
        return Paired(0, None, None, 0, 0, None)
    mean, sd, _ = mean_sd(diffs)
    return Paired(len(diffs), mean, sd, sum(d > 0 for d in diffs), sum(d < 0 for d in diffs), _sign_flip(diffs))


def _sign_flip(diffs: Sequence[float]) -> float | None:
    if len(diffs) > 16:
        return None
    observed = abs(sum(diffs))
    patterns = list(itertools.product((1, -1), repeat=len(diffs)))
    extreme = sum(abs(sum(s * d for s, d in zip(signs, diffs, strict=True))) >= observed - 1e-12 for signs in patterns)
    return extreme / len(patterns)
