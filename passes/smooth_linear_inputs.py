"""SmoothQuant smoothing, folded (no run-time op), its strength chosen per layer on held-out samples.

For linears reading one input X (q/k/v after a norm, gate/up after a norm, ...):

    X W = (X diag(1/lambda)) (diag(lambda) W)
    lambda_j = max(a_j^alpha / w_j^(1-alpha), rho * median_k lambda_k),   rho = 1/2
    a_j = max over the calibration buffer of |X_j|,   w_j = max over the group's weights of |W_j,:|

moves activation outliers into the weights before both are quantized. diag(lambda) W is folded
into each weight's rows; X diag(1/lambda) into X's producer (qvla_compiler.producers): a norm's
weight, a preceding linear's output channels (also `v` for the O projection and `up` through a
SwiGLU/GeGLU gate). In floating point the rewritten model computes the same function (tested to
~1e-5). A channel never active on the buffer (a_j = 0) gets the median lambda: nothing is known
about it, and the median keeps the rule invariant to a global rescaling of X or W.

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
choice ignores a later head rotation of O inputs and uses one activation scale per weight (as
without --per-step-scales).

Unrolled denoising steps run one copy of a linear per step, all reading the same stored weight:
they are smoothed together or not at all. One lambda (statistics pooled over every copy's input)
is folded once into the shared weights and once into each distinct fold constant, which must be
used by the copies' producers only (a norm weight shared by the steps' norms, an `up` weight
shared by the steps' gates). Inputs whose producer absorbs nothing, that feed other consumers
too, or whose weights or fold constants are also used outside the group get no smoothing, with
the reason recorded in `skipped`.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.linear_fold import _scaled, scale_input_channels, scale_output_channels
from qvla_compiler.passes.find_layer_roles import LinearLayer
from qvla_compiler.producers import Producer, data_uses, find_producer
from qvla_compiler.quant_math import activation_scale, qrange, quantize_weight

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


@dataclasses.dataclass
class InputGroup:
    """Linears reading one input X, and where X's transform folds. With unrolled steps sharing the
    weights, `xs` holds every step's copy of X and `producers` each copy's producer."""

    xs: list[ir.Value]
    linears: list[LinearLayer]  # one per distinct weight (the first copy's)
    members: list[LinearLayer]  # every linear of every copy
    producers: list[Producer]

    @property
    def key(self) -> str:
        return self.xs[0].name

    @property
    def x(self) -> ir.Value:
        return self.xs[0]

    @property
    def producer(self) -> Producer:
        return self.producers[0]


def input_groups(layers: Sequence[LinearLayer], all_layers: Sequence[LinearLayer]) -> tuple[list[InputGroup], dict[str, str]]:
    """Group selected linears by input (merging step copies that share weights); the reason
    string for every linear that cannot be smoothed."""
    by_output = {l.output.name: l for l in all_layers}
    weight_users = Counter(id(l.weight) for l in all_layers)
    copies: dict[str, list[LinearLayer]] = {}
    for l in layers:
        copies.setdefault(l.node.inputs[0].name, []).append(l)
    merged: dict[frozenset, list[list[LinearLayer]]] = {}
    for members in copies.values():
        merged.setdefault(frozenset(id(l.weight) for l in members), []).append(members)
    result, skipped = [], {}
    for weights, step_copies in merged.items():
        members = [l for c in step_copies for l in c]
        reason = None
        if any(weight_users[w] != sum(id(l.weight) == w for l in members) for w in weights):
            reason = "a weight is also used by linears outside this input group (steps that read different inputs)"
        producers = []
        for c in step_copies if reason is None else ():
            producer = find_producer(c[0].node.inputs[0], c[0].in_features, by_output)
            reason = _why_not(c, producer)
            if reason:
                break
            producers.append(producer)
        if reason is None:
            reason = _why_not_shared(step_copies, producers, all_layers)
        if reason:
            skipped.update({l.name: reason for l in members})
            continue
        linears = {}  # one per distinct weight, in the first copy's order
        for l in step_copies[0]:
            linears.setdefault(id(l.weight), l)
        result.append(InputGroup([c[0].node.inputs[0] for c in step_copies], list(linears.values()), members, producers))
    return result, skipped


def _why_not(copy: list[LinearLayer], p: Producer) -> str | None:
    """Why one copy's input cannot be smoothed on its own terms."""
    x = copy[0].node.inputs[0]
    mine = {id(l.node) for l in copy}
    if any(id(use.node) not in mine for use in data_uses(x)):
        return "its input also feeds ops that are not smoothed with it"
    if p.kind == "none":
        return p.reason
    if p.kind in ("linear", "gate") and len(data_uses(p.linear.output)) != 1:
        return f"the output of {p.linear.name} has other consumers"
    return None


def _why_not_shared(step_copies: list[list[LinearLayer]], producers: list[Producer], all_layers) -> str | None:
    """Every fold constant must be used only by the group's own producers (one per copy)."""
    if len({p.kind for p in producers}) != 1:
        return "the step copies of its input are produced in different ways"
    own = {id(c[0].node.inputs[0].producer()) for c in step_copies}
    if producers[0].kind == "norm":
        for p in producers:
            for const in (p.gamma, p.beta):
                if const is not None and any(id(u.node) not in own for u in const.uses()):
                    return "the norm weight is shared with other nodes"
        return None
    folded = {id(p.linear.node) for p in producers}
    weights = {id(p.linear.weight) for p in producers}
    by_weight: dict[int, list[LinearLayer]] = {}
    for l in all_layers:
        if id(l.weight) in weights:
            by_weight.setdefault(id(l.weight), []).append(l)
    for p in producers:
        users = by_weight[id(p.linear.weight)]
        if any(id(l.node) not in folded for l in users):
            return f"the weight of {p.linear.name} is also used by linears whose output is not this input"
        if any(l.bias is not p.linear.bias for l in users):
            return f"the step copies of {p.linear.name} share a weight but not a bias"
    return None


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
    fits = [stats.fold_rows(f) for f in range(_FOLDS)]
    if min(len(r) for r in fits) == 0:
        return SmoothingChoice(strength, {}, smoothing_factors(stats.total_absmax, w_absmax, strength))
    rng = np.random.default_rng(seed)
    columns = np.sort(rng.choice(weight.shape[1], min(weight.shape[1], _CHECK_COLUMNS), replace=False))
    w = weight[:, columns].astype(np.float32)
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


def _quantized_error(fit: np.ndarray, held: np.ndarray, w: np.ndarray, ref: np.ndarray, lam: np.ndarray, config) -> float:
    """|| Q_x(held / lam) Q_w(lam W) - held W ||^2 with Q_x's scale fitted on `fit`."""
    lam = lam.astype(np.float32)
    wq = quantize_weight(lam[:, None] * w, config.weight_bits, config.weight_block, config.clip_divisors).dequantize()
    x = held / lam
    if config.act_bits is not None:
        lo, hi = qrange(config.act_bits)
        s = float(activation_scale(np.percentile(np.abs(fit / lam), config.act_percentile), config.act_bits))
        x = np.clip(np.round(x / s), lo, hi) * s
    d = (x @ wq - ref).astype(np.float64)
    return float((d * d).sum())


class SmoothLinearInputsPass(ir.passes.InPlacePass):
    """Fold lambda per group: `factors` maps InputGroup.key to lambda (groups without an entry are
    left alone). Shared weights and fold constants are scaled once."""

    def __init__(self, groups: Sequence[InputGroup], factors: dict[str, np.ndarray]):
        super().__init__()
        self.groups = [g for g in groups if g.key in factors]
        self.factors = factors

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        for g in self.groups:
            lam = np.asarray(self.factors[g.key], np.float32)
            for l in g.linears:
                scale_input_channels(l.node, lam)
            done = set()
            for p in g.producers:
                const = p.gamma if p.kind == "norm" else p.linear.weight
                if id(const) in done:
                    continue
                done.add(id(const))
                if p.kind == "norm":
                    _scaled(p.gamma, (1.0 / lam).reshape(p.gamma.const_value.shape))
                    if p.beta is not None:
                        _scaled(p.beta, 1.0 / lam)
                else:
                    scale_output_channels(p.linear.node, p.linear.bias, 1.0 / lam)
        return ir.passes.PassResult(model, modified=bool(self.groups))
