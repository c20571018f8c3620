"""SmoothQuant smoothing, folded (no run-time op), its strength chosen per layer on held-out samples.

For linears reading one input X (q/k/v after a norm, gate/up after a norm, ...):

    X W = (X diag(1/lambda)) (diag(lambda) W)
    lambda_j = max(a_j^alpha / w_j^(1-alpha), rho * median_k lambda_k),   rho = 1/2
    a_j = max over the calibration buffer of |X_j|,   w_j = max over the group's weights of |W_j,:|

moves activation outliers into the weights before both are quantized. diag(lambda) W is folded
into each weight's rows; X diag(1/lambda) into X's producer (qvla_compiler.ir.producers): a norm's
weight, a preceding linear's output channels (also `v` for the O projection and `up` through a
SwiGLU/GeGLU gate). In floating point the rewritten model computes the same function (tested to
~1e-5). A channel never active on the buffer (a_j = 0) gets the median lambda: nothing is known
about it, and the median keeps the rule invariant to a global rescaling of X or W.

The strength alpha of each group is chosen on held-out calibration samples
(qvla_compiler/smoothing_choice.py: plain SmoothQuant overfits a small buffer).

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

from qvla_compiler.ir.fold import _scaled, scale_input_channels, scale_output_channels
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.ir.producers import Producer, data_uses, find_producer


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
