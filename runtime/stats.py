"""Confidence intervals for success rates, and the paired test of two policies on the same seeds.

Wilson score interval for k successes in n Bernoulli trials at normal quantile z:
    p = k / n,  centre = (p + z^2 / 2n) / (1 + z^2 / n),
    half = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / 4n^2),
    interval = [centre - half, centre + half]  (clipped to [0, 1]).
Unlike the normal ("Wald") interval it stays inside [0, 1] and is not degenerate at k = 0 or n,
which matters here: a suite at 100% over 20 episodes is [0.839, 1], not [1, 1].

Two policies run on the same seeds give paired outcomes. Only the discordant pairs carry evidence
of a difference: b episodes where the reference succeeds and the model fails, c the other way.
Under "no difference" each discordant pair is a fair coin, so the exact (binomial) McNemar test's
two-sided p-value is
    p = min(1, 2 * P[X <= min(b, c)]),   X ~ Binomial(b + c, 1/2),
and p = 1 when there is no discordant pair.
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


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for b and c discordant pairs (module docstring)."""
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be >= 0, got {b}, {c}")
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def episode_outcomes(records) -> dict[tuple[str, int], bool]:
    """Success per (suite, seed) of qvla-eval's per-episode records."""
    return {(r["suite"], int(r["seed"])): bool(r["success"]) for r in records}


def paired_outcomes(reference: dict, model: dict) -> dict:
    """Compare success per episode key (e.g. (suite, seed)) on the keys both ran: how many pairs,
    `reference_only` = b, `model_only` = c, the exact McNemar p-value."""
    keys = sorted(set(reference) & set(model))
    b = sum(1 for k in keys if reference[k] and not model[k])
    c = sum(1 for k in keys if model[k] and not reference[k])
    return {"pairs": len(keys), "reference_only": b, "model_only": c, "mcnemar_p": mcnemar_exact(b, c)}


def paired_by_suite(reference: dict, model: dict) -> dict[str, dict]:
    """`paired_outcomes` of each suite apart, for (suite, seed) keys: {suite: its comparison}, the
    suites the model ran in order of first appearance."""
    suites = dict.fromkeys(k[0] for k in model)
    return {s: paired_outcomes({k: v for k, v in reference.items() if k[0] == s},
                               {k: v for k, v in model.items() if k[0] == s}) for s in suites}


def paired_cell(paired: dict | None) -> str:
    """"b / c, p = P" of a paired comparison (b: only the reference solved, c: only the model), "-" without one."""
    if not paired or not paired.get("pairs"):
        return "-"
    return f"{paired['reference_only']} / {paired['model_only']}, p = {paired['mcnemar_p']:.3g}"
