"""SmoothQuant smoothing, folded: no run-time op.

For linears reading one input X (e.g. q/k/v after a norm, gate/up after a norm):

    X W = (X diag(1/lambda)) (diag(lambda) W),   lambda_j = max|X_j|^a / max_W max|W_j,:|^(1-a)

moves activation outliers into the weights before both are quantized. diag(lambda) W is folded
into each weight's rows; X diag(1/lambda) into X's producer (qvla_compiler.producers): a norm's
weight, a preceding linear's output channels (also `v` for the O projection and `up` through a
SwiGLU/GeGLU gate). Inputs whose producer absorbs nothing, that feed other consumers too, or whose
weights are shared by unrolled steps get no smoothing, with the reason recorded in `skipped`.
In floating point the rewritten model computes the same function (tested to ~1e-5).
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.linear_fold import _scaled, scale_input_channels, scale_output_channels, weight_matrix
from qvla_compiler.passes.find_layer_roles import LinearLayer
from qvla_compiler.producers import Producer, data_uses, find_producer


def smoothing_factors(act_absmax: np.ndarray, weight_absmax: np.ndarray, alpha: float) -> np.ndarray:
    a = np.maximum(np.asarray(act_absmax, np.float64), 1e-8)
    w = np.maximum(np.asarray(weight_absmax, np.float64), 1e-8)
    lam = a**alpha / w ** (1 - alpha)
    return np.clip(np.where(np.asarray(act_absmax) > 0, lam, 1.0), 1e-4, 1e4).astype(np.float32)


@dataclasses.dataclass
class InputGroup:
    x: ir.Value
    linears: list[LinearLayer]
    producer: Producer


def input_groups(layers: Sequence[LinearLayer], all_layers: Sequence[LinearLayer]) -> tuple[list[InputGroup], dict[str, str]]:
    """Group selected linears by input; the reason string for every linear that cannot be smoothed."""
    by_output = {(l.bias_add or l.node).outputs[0].name: l for l in all_layers}
    weight_users = defaultdict(int)
    for l in all_layers:
        weight_users[l.weight.name] += 1
    groups: dict[str, InputGroup] = {}
    skipped = {}
    for l in layers:
        x = l.node.inputs[0]
        if weight_users[l.weight.name] > 1:
            skipped[l.name] = "weight shared by unrolled steps: one fold cannot serve every step's producer"
            continue
        groups.setdefault(x.name, InputGroup(x, [], None)).linears.append(l)
    result = []
    for g in groups.values():
        reason = _why_not(g, by_output)
        if reason:
            skipped.update({l.name: reason for l in g.linears})
        else:
            result.append(g)
    return result, skipped


def _why_not(group: InputGroup, by_output) -> str | None:
    members = {id(l.node) for l in group.linears}
    if any(id(use.node) not in members for use in data_uses(group.x)):
        return "its input also feeds ops that are not smoothed with it"
    group.producer = find_producer(group.x, group.linears[0].in_features, by_output)
    p = group.producer
    if p.kind == "none":
        return p.reason
    if p.kind == "norm" and len(p.gamma.uses()) != 1:
        return "the norm weight is shared with other nodes"
    if p.kind in ("linear", "gate") and len(data_uses((p.linear.bias_add or p.linear.node).outputs[0])) != 1:
        return f"the output of {p.linear.name} has other consumers"
    return None


class SmoothLinearInputsPass(ir.passes.InPlacePass):
    """Apply lambda per group (act_absmax: per-channel max|X| keyed by the input's value name)."""

    def __init__(self, groups: Sequence[InputGroup], act_absmax: dict[str, np.ndarray], alpha: float):
        super().__init__()
        self.groups, self.act_absmax, self.alpha = groups, act_absmax, alpha
        self.factors: dict[str, np.ndarray] = {}

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        for g in self.groups:
            w_absmax = np.max([np.abs(weight_matrix(l.node)).max(axis=1) for l in g.linears], axis=0)
            lam = smoothing_factors(self.act_absmax[g.x.name], w_absmax, self.alpha)
            for l in g.linears:
                scale_input_channels(l.node, lam)
                self.factors[l.name] = lam
            p = g.producer
            if p.kind == "norm":
                _scaled(p.gamma, (1.0 / lam).reshape(p.gamma.const_value.shape))
                if p.beta is not None:
                    _scaled(p.beta, 1.0 / lam)
            else:
                scale_output_channels(p.linear.node, p.linear.bias, 1.0 / lam)
        return ir.passes.PassResult(model, modified=bool(self.groups))
