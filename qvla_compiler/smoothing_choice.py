"""Per-layer reparameterization choices on held-out calibration samples: the SmoothQuant strength
(passes/smooth_linear_inputs.py) and whether to keep a head rotation (passes/rotate_head_channels.py);
used by qvla_compiler.reparameterize.

    lambda_j = max(a_j^alpha / w_j^(1-alpha), rho * median_k lambda_k),   rho = 1/2
    a_j = max over the calibration buffer of |X_j|,   w_j = max over the group's weights of |W_j,:|

Why plain SmoothQuant overfits a small buffer: a_j is an extreme-value statistic of a few
samples. Without smoothing, one per-tensor clip range c (the act percentile of |X|) is set by the
loudest channels, so a quiet channel that exceeds its calibration maximum on a new input still
mostly fits under c. Smoothing equalizes the channels' calibration maxima a_j / lambda_j, which
removes that headroom: c now sits near every channel's own calibration maximum, and a channel
louder on a new input is clipped. On LeRobot pi0's denoise step (random weights, 8 calibration
samples) GeGLU channels reach 5-14x their calibration maximum on fresh samples: held-out error
0.17 with alpha = 0.5 against 0.07 unsmoothed (issue 6). Small lambdas are not the cause there
(no lambda is below 0.4x its layer's median), but they are the extreme case: a channel nearly
silent on the whole buffer gets lambda_j -> 0, and a new input that uses it is amplified by
1/lambda_j far past c. The floor rho bounds that amplification to 1/rho times the median
channel's; with alpha = 1/2 (and comparable weight rows) a revived channel of median size then
still fits under c whenever the layer's loudest channel is >= 1/rho^2 = 4x its median one.

Held-out choice of alpha, per group: the buffer's samples are split in two folds (sample i in fold
i mod 2; a probe without a per-sample leading axis: its whole batch). For each alpha in
{0, a/4, a/2, 3a/4, a} (a = the configured strength; alpha = 0 means no smoothing, lambda = 1)
and each fold f:

    E_f(alpha) = || Q_x(X'_f Lambda_f^-1) Q_w(Lambda_f W) - X'_f W ||^2 / || X'_f W ||^2

with Lambda_f fitted on fold f (its a_j), Q_x the static per-tensor activation quantizer whose
scale is the act percentile of |X_f Lambda_f^-1| on fold f, Q_w the compile's weight quantizer,
and X'_f the rows of the other fold; E(alpha) pools both folds (sum of squared errors over sum of
squared references). An alpha > 0 is admissible only if it lowers the error on *both* folds
(E_f(alpha) < E_f(0) for f = 0, 1): a gain that one lucky fold carries is noise. The group gets
the admissible alpha (or 0) of least E, refitted on the whole buffer; alpha = 0 leaves it
unsmoothed, with the errors recorded. Fitting on half the buffer overfits more than the final fit
on all of it, so the check errs toward less smoothing. E is estimated on a bounded sample of rows
per calibration sample and a fixed subset of output columns: the weight quantizer acts per
column, so the error is a sum over columns, and every alpha is compared on the same rows and
columns. With a single sample nothing is held out: alpha = a, recorded as not validated. The
choice ignores a later head rotation of O inputs (that one is checked next, on the same folds,
by choose_rotation) and uses one activation scale per weight (as without --per-step-scales).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from qvla_compiler.core.quant_math import activation_scale, qrange, quantize_weight

LAMBDA_FLOOR = 0.5  # rho: lambda_j >= rho * median(lambda)
ALPHA_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)  # the grid, as fractions of the configured strength
_FOLDS = 2
_ROW_VALUES = 2**20  # per group: floats of X kept for the held-out check (4 MB)
_CHECK_COLUMNS = 256


def smoothing_factors(act_absmax: np.ndarray, weight_absmax: np.ndarray, alpha: float,
                      floor: float | None = None) -> np.ndarray:
    """lambda_j = a_j^alpha / w_j^(1-alpha), floored at floor (default LAMBDA_FLOOR) * median;
    silent channels (a_j = 0) get the median of the others (1 if all are silent)."""
    floor = LAMBDA_FLOOR if floor is None else floor
    a = np.asarray(act_absmax, np.float64)
    w = np.maximum(np.asarray(weight_absmax, np.float64), 1e-8)
    active = a > 0
    lam = np.maximum(a, 1e-8) ** alpha / w ** (1 - alpha)
    median = float(np.median(lam[active])) if active.any() else 1.0
    lam = np.where(active, np.maximum(lam, floor * median), median)
    return np.clip(lam, 1e-4, 1e4).astype(np.float32)


class ChannelStats:
    """Per-channel max|X| per fold, and a bounded random sample of X's rows per fold."""

    def __init__(self, channels: int, samples: int, seed: int = 0):
        """`samples`: how many sample-sized pieces will be added (buffer samples x step copies)."""
        self.absmax = np.zeros((_FOLDS, channels))
        self.rows: list[list[np.ndarray]] = [[] for _ in range(_FOLDS)]
        self.rows_per_sample = max(1, max(256, _ROW_VALUES // channels) // max(samples, 1))
        self.rng = np.random.default_rng(seed)

    def add(self, value: np.ndarray, folds: np.ndarray | int, samples: int = 1) -> None:
        """`folds`: the fold of each slice of `value` along axis 0 (one sample each), or one fold
        for the whole value, which then covers `samples` samples."""
        c = self.absmax.shape[1]
        if np.ndim(folds) == 0:
            slices, folds, per = [value.reshape(-1, c)], [int(folds)], self.rows_per_sample * samples
        else:
            slices, per = [value[i].reshape(-1, c) for i in range(value.shape[0])], self.rows_per_sample
        for rows, f in zip(slices, folds):
            self.absmax[f] = np.maximum(self.absmax[f], np.abs(rows).max(axis=0))
            keep = rows if len(rows) <= per else rows[np.sort(self.rng.choice(len(rows), per, replace=False))]
            self.rows[f].append(np.asarray(keep, np.float32))

    @property
    def total_absmax(self) -> np.ndarray:
        return self.absmax.max(axis=0)

    def fold_rows(self, f: int) -> np.ndarray:
        return np.concatenate(self.rows[f]) if self.rows[f] else np.zeros((0, self.absmax.shape[1]), np.float32)


@dataclasses.dataclass
class SmoothingChoice:
    alpha: float
    heldout_error: dict[float, float]  # alpha -> E(alpha); empty when not validated
    factors: np.ndarray | None  # lambda on the whole buffer; None when alpha = 0

    @property
    def validated(self) -> bool:
        return bool(self.heldout_error)


def choose_smoothing(stats: ChannelStats, weight: np.ndarray, strength: float, config, seed: int = 0) -> SmoothingChoice:
    """The admissible alpha of least two-fold held-out error E (module docstring); `weight`
    is the group's weights side by side (K, sum N); `config` a QuantConfig (bits, block, divisors,
    act bits and percentile)."""
    w_absmax = np.abs(weight).max(axis=1)
    fits = _fold_rows(stats)
    if fits is None:
        return SmoothingChoice(strength, {}, smoothing_factors(stats.total_absmax, w_absmax, strength))
    w = _check_columns(weight, seed)
    refs = [fits[1 - f] @ w for f in range(_FOLDS)]
    norms = [float((r.astype(np.float64) ** 2).sum()) for r in refs]
    fold_errors = {}  # alpha -> squared error on each fold
    for fraction in ALPHA_FRACTIONS:
        alpha = round(strength * fraction, 6)
        fold_errors[alpha] = [
            _quantized_error(fits[f], fits[1 - f], w, refs[f],
                             np.ones(len(w_absmax)) if alpha == 0 else smoothing_factors(stats.absmax[f], w_absmax, alpha), config)
            for f in range(_FOLDS)]
    errors = {a: sum(e) / max(sum(norms), 1e-30) for a, e in fold_errors.items()}
    # a gain must show on every fold, not only on their sum: one lucky fold is noise
    wins = [a for a, e in fold_errors.items() if a > 0 and all(x < y for x, y in zip(e, fold_errors[0.0]))]
    best = min([0.0, *wins], key=lambda a: (errors[a], a))
    factors = smoothing_factors(stats.total_absmax, w_absmax, best) if best > 0 else None
    return SmoothingChoice(best, {a: float(np.sqrt(e)) for a, e in errors.items()}, factors)


def _fold_rows(stats: ChannelStats) -> list[np.ndarray] | None:
    """Each fold's sampled rows of X, or None when a fold is empty (nothing is held out)."""
    fits = [stats.fold_rows(f) for f in range(_FOLDS)]
    return None if min(len(r) for r in fits) == 0 else fits


def _check_columns(weight: np.ndarray, seed: int) -> np.ndarray:
    """The fixed subset of output columns every candidate is compared on (float32)."""
    rng = np.random.default_rng(seed)
    columns = np.sort(rng.choice(weight.shape[1], min(weight.shape[1], _CHECK_COLUMNS), replace=False))
    return weight[:, columns].astype(np.float32)


def _quantized_error(fit: np.ndarray, held: np.ndarray, w: np.ndarray, ref: np.ndarray, lam: np.ndarray, config,
                     rotation: np.ndarray | None = None) -> float:
    """|| Q_x(held / lam R) Q_w(R^T lam W) - held W ||^2 with Q_x's scale fitted on `fit`
    (R = identity without `rotation`)."""
    lam = lam.astype(np.float32)
    w = lam[:, None] * w
    fit, x = fit / lam, held / lam
    if rotation is not None:
        r = rotation.astype(np.float32)
        w, fit, x = r.T @ w, fit @ r, x @ r
    wq = quantize_weight(w, config.weight_bits, config.weight_block, config.clip_divisors, config.weight_qmax).dequantize()
    if config.act_bits is not None:
        lo, hi = qrange(config.act_bits)
        s = float(activation_scale(np.percentile(np.abs(fit), config.act_percentile), config.act_bits))
        x = np.clip(np.round(x / s), lo, hi) * s
    d = (x @ wq - ref).astype(np.float64)
    return float((d * d).sum())


@dataclasses.dataclass
class RotationChoice:
    rotate: bool
    heldout_error: dict[str, float]  # "none" / "rotated" -> E; empty when not validated

    @property
    def validated(self) -> bool:
        return bool(self.heldout_error)


def choose_rotation(stats: ChannelStats, weight: np.ndarray, lam: np.ndarray | None, rotation: np.ndarray,
                    config, v: tuple[ChannelStats, np.ndarray, np.ndarray | None] | None = None,
                    seed: int = 0) -> RotationChoice:
    """Keep a head rotation R of an O projection's input only if, after the smoothing `lam` the
    layer got (None: none), it lowers the two-fold held-out error on both folds:

        E_f(R) = || Q_x(X'_f Lambda^-1 R) Q_w(R^T Lambda W) - X'_f W ||^2 / || X'_f W ||^2
               + the same for V where V is quantized: || Q_x(X'_v Lambda_v^-1) Q_w(Lambda_v W_v R) - X'_v W_v R ||^2 / ...

    with Q_x's scale fitted on fold f and X'_f the other fold's rows, as for the smoothing
    strength. The rotation is folded into W_v's columns too, so a quantized V (the backbone's)
    pays for it in its own per-column weight scales: `v` = (its input's stats, W_v with the O
    smoothing's 1/lambda already on its columns, V's own smoothing lambda). The two relative
    errors add (V's error reaches O's input through the softmax average, to first order with its
    relative size). A rotation spreads an outlier channel over its block, which helps when X has
    outlier channels and costs weight resolution when it has none (README: head rotation alone
    raised the bundled policy's W4A8 action error)."""
    terms = [(stats, weight, lam, False)] + ([(*v, True)] if v is not None else [])
    errors = {}
    for name, r in (("none", None), ("rotated", rotation)):
        per_term = [_fold_errors(s, w, l, config, r, columns, seed) for s, w, l, columns in terms]
        if any(e is None for e in per_term):
            return RotationChoice(True, {})
        errors[name] = [sum(e[f] for e in per_term) for f in range(_FOLDS)]
    keep = all(a < b for a, b in zip(errors["rotated"], errors["none"]))
    return RotationChoice(keep, {k: float(np.sqrt(np.mean(e))) for k, e in errors.items()})


def _fold_errors(stats: ChannelStats, weight: np.ndarray, lam: np.ndarray | None, config,
                 rotation: np.ndarray | None, rotate_columns: bool, seed: int) -> list[float] | None:
    """Relative squared quantized error of X W on each fold (Q_x fitted on the other), with R on
    X's channels (X R, R^T W) or on W's output columns (W R); None without rows in both folds."""
    fits = _fold_rows(stats)
    if fits is None:
        return None
    lam = np.ones(weight.shape[0], np.float32) if lam is None else np.asarray(lam, np.float32)
    w = _check_columns(weight @ rotation if rotation is not None and rotate_columns else weight, seed)
    out = []
    for f in range(_FOLDS):
        ref = fits[1 - f] @ w  # X W = (X R)(R^T W): the reference does not depend on an input rotation
        err = _quantized_error(fits[f], fits[1 - f], w, ref, lam, config, None if rotate_columns else rotation)
        out.append(err / max(float((ref.astype(np.float64) ** 2).sum()), 1e-30))
    return out
