"""SmoothQuant smoothing, folded (no run-time op), its strength chosen per layer on held-out samples.

For linears reading one input X (q/k/v after a norm, gate/up after a norm, ...):

    X W = (X diag(1/lambda)) (diag(lambda) W)
    lambda_j = max(a_j^alpha / w_j^(1-alpha), rho * median_k lambda_k),   rho = 1/2
    a_j = max over the calibration buffer of |X_j|,   w_j = max over the group's weights of |W_j,:|

diag(lambda) W is folded into each weight's rows, X diag(1/lambda) into X's producer
(qvla_compiler.ir.producers: a norm's scale, a preceding linear's output channels, `v` for the O
projection, `up` through a SwiGLU/GeGLU gate). Exact in float (tested to ~1e-5). A channel never
active on the buffer (a_j = 0) gets the median lambda. The copies of a linear in unrolled steps share
one lambda (statistics pooled), folded once into the shared weight and each fold constant; a group
whose producer absorbs nothing, or whose input, weights or fold constants are used outside it, is
not smoothed, with the reason in `skipped`.

Strength, per group: the alpha in {0, a/4, a/2, 3a/4, a} (a = --smooth) of least two-fold held-out
error (qvla_compiler.core.heldout), admissible only if it lowers the error on both folds, then
refitted on the whole buffer; with one sample alpha = a, recorded as not validated. Input: the model
as it is before this pass (after a residual rotation) and one ORT pass over the buffer; every
group's choice is made before any group is folded. Why the floor and the check:
docs/design-notes.md, *Smoothing and small buffers*.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.heldout import FOLDS, ChannelStats, ChannelStatsObserver, check_columns, fold_rows, quantized_error
from qvla_compiler.core.probes import run_with_probes
from qvla_compiler.ir.results import CompileInputs, CompilePass, Roles, Selection
from qvla_compiler.ir.fold import scale_constant, scale_input_channels, scale_output_channels, weight_matrix
from qvla_compiler.ir.linear import LinearLayer, by_output
from qvla_compiler.ir.producers import Producer, data_uses, find_producer

LAMBDA_FLOOR = 0.5  # rho: lambda_j >= rho * median(lambda)
ALPHA_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)  # the grid, as fractions of the configured strength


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
    fits = fold_rows(stats)
    if fits is None:
        return SmoothingChoice(strength, {}, smoothing_factors(stats.total_absmax, w_absmax, strength))
    w = check_columns(weight, seed)
    refs = [fits[1 - f] @ w for f in range(FOLDS)]
    norms = [float((r.astype(np.float64) ** 2).sum()) for r in refs]
    fold_errors = {}  # alpha -> squared error on each fold
    for fraction in ALPHA_FRACTIONS:
        alpha = round(strength * fraction, 6)
        fold_errors[alpha] = [
            quantized_error(fits[f], fits[1 - f], w, refs[f],
                            np.ones(len(w_absmax)) if alpha == 0 else smoothing_factors(stats.absmax[f], w_absmax, alpha), config)
            for f in range(FOLDS)]
    errors = {a: sum(e) / max(sum(norms), 1e-30) for a, e in fold_errors.items()}
    # a gain must show on every fold, not only on their sum: one lucky fold is noise
    wins = [a for a, e in fold_errors.items() if a > 0 and all(x < y for x, y in zip(e, fold_errors[0.0]))]
    best = min([0.0, *wins], key=lambda a: (errors[a], a))
    factors = smoothing_factors(stats.total_absmax, w_absmax, best) if best > 0 else None
    return SmoothingChoice(best, {a: float(np.sqrt(e)) for a, e in errors.items()}, factors)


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
    outputs = by_output(all_layers)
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
            producer = find_producer(c[0].node.inputs[0], c[0].in_features, outputs)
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
                    scale_constant(p.gamma, (1.0 / lam).reshape(p.gamma.const_value.shape))
                    if p.beta is not None:
                        scale_constant(p.beta, 1.0 / lam)
                else:
                    scale_output_channels(p.linear.node, p.linear.bias, 1.0 / lam)
        return ir.passes.PassResult(model, modified=bool(self.groups))


_NOT_VALIDATED = "alpha not validated: no held-out calibration samples (a single one), or smooth_heldout is off"


class SmoothLinearInputs(CompilePass):
    """The whole transform on a compile: group the selected linears by input, measure each group's
    input on the buffer (its own run: the model as the residual rotation left it), choose its
    strength, fold; what each linear got goes to its `transforms` record."""

    reads = (CompileInputs, Roles, Selection)
    writes = (Selection,)  # the transforms records

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        config, buffer, selection = self.results.config, self.results.buffer, self.results[Selection]
        if buffer is None or config.smooth <= 0:
            return ir.passes.PassResult(model, modified=False)
        groups, skipped = input_groups(selection.selected, self.results[Roles].layers)
        for name, why in skipped.items():
            selection.transforms[name]["smooth_skipped"] = why
        observed = ChannelStatsObserver({g.key: (g.linears[0].in_features, g.xs) for g in groups}, buffer,
                                        config.calib_batch)
        if observed.readers:
            run_with_probes(model, list(observed.readers), buffer, config.calib_batch, observed)
        factors = {}
        for g in groups:
            weight = np.concatenate([weight_matrix(l.node) for l in g.linears], axis=1)
            if config.smooth_heldout:
                choice = choose_smoothing(observed.stats[g.key], weight, config.smooth, config)
            else:
                lam = smoothing_factors(observed.stats[g.key].total_absmax, np.abs(weight).max(axis=1), config.smooth)
                choice = SmoothingChoice(config.smooth, {}, lam)
            _record(selection.transforms, g, choice)
            if choice.factors is not None:
                factors[g.key] = choice.factors
        return SmoothLinearInputsPass(groups, factors)(model)


def _record(transforms: dict[str, dict], group: InputGroup, choice: SmoothingChoice) -> None:
    entry = {"smooth_alpha": choice.alpha}
    if choice.validated:
        entry["smooth_heldout_error"] = {str(a): round(e, 5) for a, e in choice.heldout_error.items()}
    else:
        entry["smooth_validation"] = _NOT_VALIDATED
    if len(group.xs) > 1:
        entry["smooth_steps"] = len(group.xs)
    if choice.factors is not None:
        entry.update(smoothed=True, smooth_into=group.producer.reason)
    else:
        errors = choice.heldout_error
        best = min((a for a in errors if a > 0), key=errors.get)
        entry["smooth_skipped"] = (f"smoothing did not lower the held-out error on both folds ({errors[0.0]:.4f} "
                                   f"unsmoothed, {errors[best]:.4f} at the best alpha {best})")
    for l in group.members:
        transforms[l.name].update(entry)
