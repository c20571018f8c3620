"""Confidence intervals for success rates.

Wilson score interval for k successes in n Bernoulli trials at normal quantile z:
    p = k / n,  centre = (p + z^2 / 2n) / (1 + z^2 / n),
    half = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / 4n^2),
    interval = [centre - half, centre + half]  (clipped to [0, 1]).
Unlike the normal ("Wald") interval it stays inside [0, 1] and is not degenerate at k = 0 or n,
which matters here: a suite at 100% over 20 episodes is [0.839, 1], not [1, 1].
"""

from __future__ import annotations

import math

Z95 = 1.959963984540054  # two-sided 95% standard-normal quantile


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """(low, high) Wilson score interval of the success probability; (0, 1) when trials == 0."""
    if trials < 0 or not 0 <= successes <= max(trials, 0):
        raise ValueError(f"need 0 <= successes <= trials, got {successes} of {trials}")
    if trials == 0:
        return 0.0, 1.0
    n = float(trials)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high
